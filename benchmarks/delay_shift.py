"""Robustness to a delay shift: the paper matrix's final agents, scored at delays they did not train on.

    python benchmarks/delay_shift.py                  # HalfCheetah-v5, every finished phase-1 and phase-3 agent
    python benchmarks/delay_shift.py --episodes 3     # a quicker look

Users ask what happens when the delay at deployment is not the one trained for (Karamzade et
al. 2025 report it for random out-of-sequence delays). This costs evaluations only: every final
agent of the matrix (``paper_matrix.py``, saved under ``runs/paper_matrix/``) is scored

- trained at U(1,32) independent: at Δ0, Δ8, Δ32 and U(1,64) independent, and on issue #31's realistic
  links (``REALISTIC``): Gamma latencies, a bursty link with loss, and U(1,32) with 10% of the states lost;
- trained at Δ32: at Δ0 and U(1,32) independent;
- trained at Δ128: at Δ0 (what the forecast error costs at the longest delay);

beside its score where it was trained. Δ0 (the env with no delay) is a diagnostic for the agents
on a belief: their actor then sees the true current state, which is what a perfect belief would
forecast, so the score is the controller's quality with no forecast error, and the gap to the
score under delay is what the forecast error costs it. Agents that read the window itself have
no such input (n/a). The delay window keeps the length the agent trained
with (32 rows), so every agent reads the shape it learnt on. U(1,64) needs a 64-row window:
agents that read the window itself (A-SAC, BPQL, ADRL) cannot take it, so their cells say
n/a; agents on a belief read the belief's forecast, and are given the matrix's h128 checkpoint
of the same belief for it (they trained with the h32 one). Scores are normalised by the
matrix's delay-free SAC and uniform-random returns, with the same evaluation seeds (10000+).

Each score is saved when it is made (``results/paper_matrix/<env>/delay_shift/``, raw returns,
committed), so a rerun scores only the agents the matrix added since, and a retrained agent
(another ``finished_at``) is scored again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from delayed_control import setting_label
from matrix.beliefs import belief_path  # the paper matrix's package: Python puts benchmarks/ on sys.path to run one
from matrix.plan import (
    AGENTS,
    PHASE1_METHODS,
    PHASE3_METHODS,
    REFERENCE,
    RESULTS,
    Budget,
    Run,
    check_simulator,
    planned_runs,
    saved_results,
)
from tqdm.auto import tqdm

from sb3_dfbt.delays import as_process
from sb3_dfbt.evaluation import EVAL_SEED_OFFSET, evaluate_returns, normalized_return, random_returns
from sb3_dfbt.evaluation.methods import NEEDS_BELIEF, load_agent, method_env
from sb3_dfbt.files import write_text_atomic
from sb3_dfbt.report import header, machine_description, markdown_table, script_command, slug, write_markdown


class Target(NamedTuple):
    """A delay an agent is scored at: ``delay`` as ``DelayedObservation`` takes it (a process in its JSON form
    too), its arrival mode, an i.i.d. ``loss``, and a ``name`` for a process (ints and ranges name themselves)."""

    delay: Any
    arrival: str = "ordered"
    loss: float = 0.0
    name: str | None = None

    @property
    def high(self) -> int:
        """The largest latency (0: the env with no delay, which no wrapper holds)."""
        return 0 if self.delay == 0 else as_process(self.delay).max

    @property
    def label(self) -> str:
        if self.high == 0:
            return "0 (true state)"
        text = self.name if self.name is not None else setting_label(self.delay, self.arrival)  # as the matrix's rows
        return text + (f", {self.loss:.0%} loss" if self.loss else "")


#: Issue #31's realistic links, each within the trained 32-row window: Gamma latencies, a bursty
#: Gilbert–Elliott link with loss in its bad state, and the training delay with 10% of the states lost.
REALISTIC = [
    Target({"gamma": {"mean": 8, "shape": 2, "max": 32}}, "independent", name="Gamma(8, 2, max 32) independent"),
    Target(
        {"bursty": {"good": [1, 4], "bad": [8, 32], "p_good_to_bad": 0.05, "p_bad_to_good": 0.2, "loss_bad": 0.2}},
        name="Bursty (U(1,4) / U(8,32), 20% loss when bad) ordered",
    ),
    Target((1, 32), "independent", loss=0.1),
]
#: trained at -> the delays it is scored at (trained settings as paper_matrix writes them).
SHIFTS = {
    "U(1,32) independent": [Target(0), Target(8), Target(32), Target((1, 64), "independent"), *REALISTIC],
    "32": [Target(0), Target((1, 32), "independent")],
    "128": [Target(0)],  # Δ0 has no window, so the 128-row one of these agents needs no room here
}
WINDOW = 32  # the trained window length of every agent scored at a delay above
READS_THE_WINDOW = ("A-SAC", "BPQL", "ADRL")


def fits(method: str, target: Target) -> bool:
    """Whether an agent of ``method`` can be scored at ``target``: one that reads the 32-row window itself cannot
    see a longer delay, nor the true state at Δ0."""
    return method not in READS_THE_WINDOW or 0 < target.high <= WINDOW


def shift_env(run, target: Target, budget: Budget):
    """The env an agent of ``run`` is scored in at ``target``: its trained window length where that holds it."""
    high = target.high
    if not fits(run.method, target):
        return None
    if high == 0:  # the true current state, in the observation space of the belief's forecasts
        return gym.make(run.env_id)
    beliefs = {}
    if run.method in NEEDS_BELIEF:
        kind = NEEDS_BELIEF[run.method]
        checkpoint = belief_path(run.env_id, kind, 32 if high <= 32 else 128, budget)
        if not checkpoint.is_file():  # the matrix has not pretrained this horizon yet: the cell waits for it
            return None
        beliefs = {kind: str(checkpoint)}
    return method_env(
        run.env_id,
        run.method,
        target.delay,
        beliefs=beliefs,
        arrival=target.arrival,
        horizon=max(WINDOW, high),
        loss=target.loss,
    )


def cached_returns(run: Run, result: dict, target: Target, budget: Budget, episodes: int) -> tuple[Path, list | None]:
    """Where the agent's score at ``target`` is saved, and the saved returns (``None``: not scored yet, or the
    agent was trained again since)."""
    label = target.label
    cache = budget.results / slug(run.env_id) / "delay_shift" / f"{run.name(budget)}@{slug(label)}_{episodes}ep.json"
    if cache.is_file():
        saved = json.loads(cache.read_text())
        if saved["agent_finished_at"] == result["finished_at"]:
            return cache, saved["returns"]
    return cache, None


def agent_file(run: Run, result: dict, budget: Budget) -> Path:
    """The trained agent (not committed: a fresh clone has only the scores saved while it existed)."""
    return budget.agents / slug(run.env_id) / result["agent"]


def shift_returns(
    run: Run,
    result: dict,
    target: Target,
    budget: Budget,
    episodes: int,
    cached: tuple[Path, list | None] | None = None,
):
    """The agent's returns at ``target`` (saved, or measured now and saved); ``None`` where it cannot be scored.
    ``cached``: what ``cached_returns`` gave for it, where the caller has read it already."""
    label = target.label
    cache, saved = cached if cached is not None else cached_returns(run, result, target, budget, episodes)
    if saved is not None:
        return saved
    env = shift_env(run, target, budget)
    if env is None:
        return None
    # Loaded without the env: a belief agent keeps the env's belief (h128 at U(1,64)), not its own.
    agent = load_agent(run.method, agent_file(run, result, budget))
    returns = [float(x) for x in evaluate_returns(agent, env, episodes, EVAL_SEED_OFFSET)]
    record = dict(
        agent=result["agent"], agent_finished_at=result["finished_at"], scored=label, episodes=episodes, returns=returns
    )
    write_text_atomic(cache, json.dumps(record, indent=1) + "\n")
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=50_000, help="the matrix runs' length (their file names)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--agents", type=Path, default=AGENTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    check_simulator()
    budget = Budget(steps=args.steps, results=args.results, agents=args.agents)
    runs = [r for r in planned_runs((1, 3)) if r.env_id == args.env]  # phase 3: #30's variants
    results = saved_results(runs, budget)
    sac = [np.mean(results[r]["returns"]) for r in runs if r.method == REFERENCE and r in results]
    if not sac:
        raise SystemExit(
            f"no delay-free SAC run of {args.env} saved yet under {budget.results}: run paper_matrix.py first"
        )
    r_sac, r_random = float(np.mean(sac)), float(np.mean(random_returns(args.env, args.episodes)))
    rows = shift_rows(runs, results, budget, args.episodes, r_random, r_sac)
    report(args, budget, rows, r_sac, r_random)


def shift_rows(runs: list, results: dict, budget: Budget, episodes: int, r_random: float, r_sac: float) -> list[dict]:
    """One row per (trained setting, method, shifted delay): each run's normalised score there, and at home."""
    cells = [
        (trained, method, target)
        for trained, targets in SHIFTS.items()
        for method in (*PHASE1_METHODS, *PHASE3_METHODS)
        for target in targets
    ]
    rows = []
    for trained, method, target in tqdm(cells, desc="delay-shift cells"):
        mine = [r for r in runs if r.method == method and r.setting == trained and r in results]
        # A run whose agent is gone (another machine's, or lost with one) and that was never scored here is left
        # out of the cell, at home too, so both columns are over the same runs; the table counts it.
        cached = {r: cached_returns(r, results[r], target, budget, episodes) for r in mine}  # each file read once
        absent = [r for r in mine if cached[r][1] is None and not agent_file(r, results[r], budget).is_file()]
        mine = [r for r in mine if r not in absent]
        home = [normalized_return(float(np.mean(results[r]["returns"])), r_random, r_sac) for r in mine]
        label, scores = target.label, []
        for r in mine:
            ret = shift_returns(r, results[r], target, budget, episodes, cached[r])
            if ret is None:
                break
            scores.append(normalized_return(float(np.mean(ret)), r_random, r_sac))
        rows.append(
            dict(
                method=method,
                trained=trained,
                scored=label,
                runs=len(scores),
                absent=len(absent) if fits(method, target) else 0,
                home=home,
                scores=scores,
                fits=fits(method, target),
            )
        )
    return rows


def report(args: argparse.Namespace, budget: Budget, rows: list[dict], r_sac: float, r_random: float) -> None:
    """The table (Markdown and JSON) of the shifted scores, printed too."""

    def fmt(xs: list[float]) -> str | None:
        return f"{np.mean(xs):.2f} ± {np.std(xs):.2f}" if xs else None

    lines = header(
        f"Delay shift: {args.env}",
        f"the final agents of `paper_matrix.py` ({args.steps} steps), each scored on {args.episodes} deterministic "
        f"episodes (seeds 10000+) at another delay; normalised by the matrix's R_sac = {r_sac:.1f} and "
        f"R_random = {r_random:.1f}",
        "windows keep the trained length (32); n/a: the agent reads the window itself, and 64 steps do not fit in it "
        "(U(1,64)) or there is no window (0: the env with no delay, where an agent on a belief sees the true state, "
        "and its score is the controller's quality without forecast error); "
        "– with runs 0 where the agent exists: the belief of that horizon (h128) is not pretrained yet; "
        "its score there: the same runs at the delay they trained on; agents absent: finished runs never scored at "
        "that delay whose agent is not on this machine (agents are not committed), left out of both columns",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(
        [
            {
                "method": r["method"],
                "trained at": r["trained"],
                "its score there": fmt(r["home"]),
                "scored at": r["scored"],
                "runs": r["runs"],
                "agents absent": r.get("absent", 0),
                "normalised": fmt(r["scores"]) if r["fits"] else "n/a",
            }
            for r in rows
        ],
        align="llllrrl",
    )
    out = budget.results / f"delay_shift_{slug(args.env)}"
    write_markdown(out.with_suffix(".md"), lines)
    write_text_atomic(
        out.with_suffix(".json"), json.dumps(dict(r_sac=r_sac, r_random=r_random, rows=rows), indent=1) + "\n"
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
