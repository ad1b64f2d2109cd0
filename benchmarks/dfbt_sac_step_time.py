"""Training wall time per env step: DFBT-SAC (both actor inputs) against A-SAC, side by side.

    python benchmarks/dfbt_sac_step_time.py                       # HalfCheetah-v5, U(1,32) ordered and independent
    python benchmarks/dfbt_sac_step_time.py --steps 1500 --rounds 1   # quick look

DFBT-SAC does more per env step than SAC on the flattened delayed env (A-SAC): the env's
belief call for acting, one batched belief call for the states delivered beside a fresher one
(``actor_input="forecast"``), and the transition bookkeeping. Each round trains DFBT-SAC and
A-SAC *at the same time*, one process and one thread each, on the same delay, so load on a
shared machine hits both alike; the ratio of the two is taken per round and the table reports
the median. The belief is an untrained DFBT of the default (CPU) size with horizon 32: its
weights do not change its cost. Writes ``results/dfbt_sac_step_time.{md,csv,png}``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from sb3_dfbt import DFBTSAC, BeliefObservation, DelayedObservation
from sb3_dfbt.belief import DFBT
from sb3_dfbt.report import (
    header,
    machine_description,
    markdown_table,
    new_figure,
    save_figure,
    script_command,
    write_csv,
    write_markdown,
)

RESULTS = Path(__file__).resolve().parent / "results"


def time_one(
    env_id: str, method: str, delay: tuple[int, int], arrival: str, steps: int, learning_starts: int, seed: int
) -> dict:
    """Train one agent for ``steps`` env steps; return its seconds per step after ``learning_starts``."""
    th.set_num_threads(1)
    th.manual_seed(seed)
    base = gym.make(env_id)
    obs_dim, act_dim = base.observation_space.shape[0], base.action_space.shape[0]
    if method == "A-SAC":
        model = SAC(
            "MlpPolicy",
            DelayedObservation(base, delay, arrival=arrival, flatten=True),
            learning_starts=learning_starts,
            seed=seed,
        )
    else:
        env = BeliefObservation(
            DelayedObservation(base, delay, arrival=arrival), DFBT(obs_dim, act_dim, horizon=delay[1]), device="cpu"
        )
        actor_input = method.split("(")[1].rstrip(")")
        model = DFBTSAC("MlpPolicy", env, actor_input=actor_input, learning_starts=learning_starts, seed=seed)

    class Clock(BaseCallback):
        start = None

        def _on_step(self) -> bool:
            if self.num_timesteps == learning_starts:
                self.start = time.perf_counter()
            return True

    clock = Clock()
    model.learn(steps, callback=clock)
    seconds = (time.perf_counter() - clock.start) / (steps - learning_starts)
    per_step = getattr(model, "n_transitions", None)
    return dict(
        method=method,
        seconds_per_step=seconds,
        transitions_per_step=None if per_step is None else per_step / model.num_timesteps,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--high", type=int, default=32, help="delays U(1, high)")
    parser.add_argument("--steps", type=int, default=3000, help="env steps per run (timed after --learning-starts)")
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()

    pairs = [(arrival, mode) for arrival in ("ordered", "independent") for mode in ("forecast", "acted")]
    rows = timed_rows(args, pairs)

    stem = args.results / "dfbt_sac_step_time"
    write_csv(stem.with_suffix(".csv"), rows)
    lines = header(
        f"DFBT-SAC training time per env step against A-SAC, {args.env}, U(1,{args.high})",
        f"{args.steps} env steps per run, timed after {args.learning_starts} (one gradient step per env step, SB3 SAC "
        f"defaults), {args.rounds} rounds; each DFBT-SAC run runs at the same time as an A-SAC run (2 processes, one "
        "thread each)",
        "belief: untrained DFBT, default config, horizon 32, on the CPU",
        command=script_command(__file__),
        machine=machine_description(),
    )
    summary, table = [], []
    for arrival, mode in pairs:
        rs = [r for r in rows if r["arrival"] == arrival and r["method"] == f"DFBT-SAC ({mode})"]
        ratio = statistics.median(r["ratio"] for r in rs)
        summary.append((f"{arrival}\n{mode}", ratio))
        table.append(
            {
                "arrival": arrival,
                "method": f"DFBT-SAC ({mode})",
                "DFBT-SAC ms/step (median)": statistics.median(r["dfbt_ms"] for r in rs),
                "A-SAC ms/step (median)": statistics.median(r["asac_ms"] for r in rs),
                "ratio (median of rounds)": f"{ratio:.2f}×",
                "transitions/step": statistics.mean(r["transitions_per_step"] for r in rs),
            }
        )
    lines += markdown_table(
        table,
        align="llrrrr",
        formats={"DFBT-SAC ms/step (median)": ".1f", "A-SAC ms/step (median)": ".1f", "transitions/step": ".2f"},
    )
    write_markdown(stem.with_suffix(".md"), lines)

    fig = new_figure((6, 3.5))
    ax = fig.subplots()
    ax.bar([s[0] for s in summary], [s[1] for s in summary], color="tab:blue")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.3, color="tab:red", ls="--", lw=0.8, label="1.3× budget")
    ax.set_ylabel("DFBT-SAC / A-SAC wall time per step")
    ax.set_title(f"{args.env}, U(1,{args.high}), side by side")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, stem.with_suffix(".png"))
    print("\n".join(lines))


def timed_rows(args: argparse.Namespace, pairs: list[tuple[str, str]]) -> list[dict]:
    """Each round's runs: a DFBT-SAC run beside an A-SAC run, for every (arrival, actor input) of ``pairs``."""
    delay = (1, args.high)
    rows = []
    with ProcessPoolExecutor(max_workers=2) as pool:
        for r in tqdm(range(args.rounds * len(pairs)), desc="side-by-side runs"):
            arrival, mode = pairs[r % len(pairs)]
            method = f"DFBT-SAC ({mode})"
            jobs = [
                pool.submit(time_one, args.env, m, delay, arrival, args.steps, args.learning_starts, r)
                for m in (method, "A-SAC")
            ]
            dfbt, asac = (j.result() for j in jobs)
            rows.append(
                dict(
                    round=r // len(pairs),
                    arrival=arrival,
                    method=method,
                    dfbt_ms=1e3 * dfbt["seconds_per_step"],
                    asac_ms=1e3 * asac["seconds_per_step"],
                    ratio=dfbt["seconds_per_step"] / asac["seconds_per_step"],
                    transitions_per_step=dfbt["transitions_per_step"],
                )
            )
    return rows


if __name__ == "__main__":
    main()
