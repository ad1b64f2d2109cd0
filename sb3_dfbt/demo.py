"""``sb3-dfbt demo``: the whole pipeline on one small task, in minutes on a laptop CPU.

1. collect an offline dataset of the task (random actions, a short SAC run's replay, that
   policy's rollouts), written as a Minari dataset;
2. pretrain DFBT on it for the delay's horizon and score its forecasts per horizon;
3. train DFBT-SAC (the tuned config where one ships for the setting, else the best shared-settings variant;
   and the paper's), SAC on the same DFBT belief, BPQL and A-SAC in the delayed env, and
   delay-free SAC for the reference, with the same SAC settings, budget and seed, several at
   once (one thread each);
4. evaluate each on held-out seeds in the delayed env and print the normalised returns;
   the table (``demo.md``, ``demo.csv``) and the plots (``demo.png``) go to ``--out``.

The default, delayed Pendulum-v1 at Δ = 16 with 6k steps per agent, is a setting where
``benchmarks/delayed_control.py`` shows the methods apart (see its Pendulum table), at a
budget that fits 10 minutes on 2 cores. At Δ = 8 DFBT-SAC, BPQL and delay-free SAC all reach
1.00 and the demo could not tell them apart.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from queue import Empty, Queue
from typing import Any

import numpy as np
import torch as th

from sb3_dfbt.belief import make_belief, train_belief
from sb3_dfbt.belief.evaluate import horizon_errors
from sb3_dfbt.data import (
    Episode,
    NormStats,
    WindowDataset,
    collect_mixed,
    dataset_name,
    split_episodes,
    write_minari_dataset,
)
from sb3_dfbt.evaluation import normalized_return, random_returns
from sb3_dfbt.evaluation.methods import method_inputs, train_and_evaluate
from sb3_dfbt.extras import needs_extra
from sb3_dfbt.report import (
    MISSING,
    command_line,
    header,
    machine_description,
    markdown_table,
    new_figure,
    plot_learning_curves,
    save_figure,
    slug,
    write_csv,
    write_markdown,
)

with needs_extra("report", "the sb3-dfbt command (its demo's tables, plots and progress)"):
    from matplotlib.figure import Figure
    from rich.console import Console
    from rich.table import Table
    from tqdm.auto import tqdm

#: Where a tuned DFBT-SAC config ships for the demo's task and delay (``hyperparams/dfbt_sac.yml``, from an Optuna
#: study checked on unseen seeds), the demo runs it. Elsewhere it runs DFBT-SAC(1) on the inputs it acted on, the
#: best variant under SB3's shared SAC settings (benchmarks/results/dfbt_sac_variants: Pendulum-v1 Δ16, 6000 steps).
TUNED_METHODS = {("Pendulum-v1", 16): "DFBT-SAC (tuned, Pendulum Δ16)"}
#: The paper's DFBT-SAC (N = 8, the actor on forecasts) runs beside it, so the demo shows what the choice is worth.
COMPARED_METHODS = ("DFBT-SAC (forecast)", "SAC on DFBT belief", "BPQL", "A-SAC", "SAC (no delay)")


def demo_methods(env_id: str, delay: int) -> tuple[str, ...]:
    """The demo's methods for ``env_id`` at ``delay``: our DFBT-SAC first, the reference last.

    >>> demo_methods("Pendulum-v1", 16)[0], demo_methods("Pendulum-v1", 8)[0]
    ('DFBT-SAC (tuned, Pendulum Δ16)', 'DFBT-SAC(1) (acted)')
    """
    return (TUNED_METHODS.get((env_id, delay), "DFBT-SAC(1) (acted)"), *COMPARED_METHODS)


#: The default setting's methods.
DEMO_METHODS = demo_methods("Pendulum-v1", 16)


@dataclass
class DemoBudget:
    """Sizes of each stage; the defaults fit 10 minutes on 2 cores for Pendulum-v1."""

    random_steps: int = 5_000
    sac_data_steps: int = 5_000
    policy_steps: int = 5_000
    #: DFBT's pretraining, in updates (not seconds: the same command gives the same belief on any machine);
    #: 3000 is what ``benchmarks/delayed_control.py`` uses for Pendulum (57 s with 2 threads here).
    pretrain_updates: int = 3_000
    agent_steps: int = 6_000
    eval_every: int = 1_000
    episodes: int = 10
    sac_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        counts = ("random_steps", "sac_data_steps", "policy_steps", "pretrain_updates", "agent_steps", "eval_every")
        for name in (*counts, "episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DemoBudget.{name}={value!r} must be an int >= 1")


@dataclass
class DemoRow:
    method: str
    returns: list[float]
    normalized: float
    seconds_per_step: float
    curve: list[tuple[int, float]]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))


def _report(queue: Queue, n: int) -> None:
    queue.put(n)


def _train_worker(job: dict[str, Any], queue: Queue) -> dict[str, Any]:
    th.set_num_threads(1)
    return train_and_evaluate(**job, on_steps=functools.partial(_report, queue))


def run_demo(
    env_id: str = "Pendulum-v1",
    delay: int = 16,
    out: str | os.PathLike = "demo_results",
    seed: int = 0,
    jobs: int = 2,
    budget: DemoBudget | None = None,
    progress: bool = True,
) -> list[DemoRow]:
    """Run the pipeline; return one row per method (:func:`demo_methods`) and write table and plots to ``out``."""

    budget = budget or DemoBudget()
    for name, value in (("delay", delay), ("jobs", jobs)):  # checked before the minutes of data collection
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}={value!r} must be an int >= 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    console = Console(width=None if Console().is_terminal else 120)
    started = time.perf_counter()
    stage_seconds: dict[str, float] = {}

    console.rule(f"[1/4] offline data: {env_id}")
    t0 = time.perf_counter()
    dataset_id, episodes = _collect_data(env_id, budget=budget, seed=seed, out=out, progress=progress)
    stage_seconds["collect"] = time.perf_counter() - t0
    console.print(
        f"{dataset_id}: {len(episodes)} episodes, {sum(len(e) for e in episodes)} steps -> {out / 'datasets'}"
    )

    console.rule(f"[2/4] pretrain DFBT, horizon {delay}")
    t0 = time.perf_counter()
    checkpoint, forecast = _pretrain_dfbt(
        env_id, dataset_id, episodes, delay=delay, budget=budget, seed=seed, out=out, progress=progress
    )
    stage_seconds["pretrain"] = time.perf_counter() - t0
    console.print(
        "forecast L1 by horizon (DFBT vs 'the state does not change'): "
        + ", ".join(f"h{h}: {forecast.l1('dfbt', h)} vs {forecast.l1('guess', h)}" for h in forecast.horizons)
    )

    console.rule(f"[3/4] train {', '.join(demo_methods(env_id, delay))}: Δ = {delay}, {budget.agent_steps} steps each")
    t0 = time.perf_counter()
    job_list = _agent_jobs(env_id, delay=delay, seed=seed, budget=budget, checkpoint=checkpoint, out=out)
    results = _train_all(job_list, jobs, progress)
    stage_seconds["agents"] = time.perf_counter() - t0

    console.rule("[4/4] evaluate")
    rows, r_random, r_sac = _score(env_id, budget, results)
    total = time.perf_counter() - started
    _print_table(console, env_id, delay=delay, budget=budget, rows=rows, r_random=r_random, r_sac=r_sac)
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in stage_seconds.items())
    console.print(f"wall time {total:.0f} s ({timing}); results in {out}/")

    _write_results(
        out,
        env_id,
        delay=delay,
        budget=budget,
        rows=rows,
        r_random=r_random,
        r_sac=r_sac,
        forecast=forecast,
        total=total,
        stage_seconds=stage_seconds,
    )
    return rows


@dataclass
class ForecastCheck:
    """The pretrained belief's L1 error per horizon, beside the "state does not change" guess."""

    horizons: list[int]
    dfbt: dict[int, dict[str, Any]]
    guess: dict[int, dict[str, Any]]

    def l1(self, which: str, h: int) -> str:
        """``which``'s ("dfbt" or "guess") L1 at horizon ``h``, or the missing mark where no window reached it."""
        value = getattr(self, which)[h]["l1"]
        return MISSING if value is None else f"{value:.3f}"


def _collect_data(
    env_id: str, *, budget: DemoBudget, seed: int, out: Path, progress: bool
) -> tuple[str, list[Episode]]:
    """Random, SAC-replay and policy data, written as one Minari dataset under ``out/datasets``."""
    threads = th.get_num_threads()
    th.set_num_threads(1)  # SAC's small networks gain nothing from more, and lose much when a core is busy
    mixed = collect_mixed(
        env_id, budget.random_steps, budget.sac_data_steps, budget.policy_steps, seed=seed, progress=progress
    )
    th.set_num_threads(threads)
    dataset_id = dataset_name(env_id, "mixed")
    write_minari_dataset(
        dataset_id, mixed.mixed, env_id, root=out / "datasets", algorithm_name="sb3-dfbt demo", overwrite=True
    )
    return dataset_id, mixed.mixed


def _pretrain_dfbt(
    env_id: str,
    dataset_id: str,
    episodes: list[Episode],
    *,
    delay: int,
    budget: DemoBudget,
    seed: int,
    out: Path,
    progress: bool,
) -> tuple[Path, ForecastCheck]:
    """DFBT pretrained for the demo's number of updates, saved as ``out/dfbt-h<Δ>.pt``, and its forecast check."""
    th.manual_seed(seed)
    train_eps, val_eps = split_episodes(episodes, 0.1, seed)
    belief = make_belief(
        "dfbt",
        episodes[0].observations.shape[1],
        episodes[0].actions.shape[1],
        delay,
        NormStats.from_episodes(train_eps),
    )
    checkpoint = out / f"dfbt-h{delay}.pt"
    val = WindowDataset(val_eps, delay)
    train_belief(
        belief,
        WindowDataset(train_eps, delay),
        val,
        max_updates=budget.pretrain_updates,
        time_budget_s=None,
        seed=seed,
        checkpoint_path=checkpoint,
        progress=progress,
        metadata=dict(dataset=dataset_id, env_id=env_id),
    )
    horizons = sorted({1, max(1, delay // 2), delay})
    errors = horizon_errors(belief, val, horizons, n_windows=1024, seed=seed)
    guess = horizon_errors(None, val, horizons, n_windows=1024, seed=seed)
    return checkpoint, ForecastCheck(horizons, errors, guess)


def agent_name(method: str) -> str:
    """The file name (no suffix) a method's agent is saved under: ASCII, one ``-`` between words.

    >>> agent_name("DFBT-SAC(1) (acted)"), agent_name("DFBT-SAC (tuned, Pendulum Δ16)")
    ('dfbt-sac-1-acted', 'dfbt-sac-tuned-pendulum-d16')
    """
    return "-".join(word for word in slug(method.replace("Δ", "d")).split("-") if word)


def _agent_jobs(
    env_id: str, *, delay: int, seed: int, budget: DemoBudget, checkpoint: Path, out: Path
) -> list[dict[str, Any]]:
    """One ``train_and_evaluate`` call per method, each saving its agent under ``out/agents``."""
    (out / "agents").mkdir(exist_ok=True)
    return [
        dict(
            env_id=env_id,
            method=m,
            delay=delay,
            seed=seed,
            steps=budget.agent_steps,
            beliefs={"dfbt": str(checkpoint)},
            eval_every=budget.eval_every,
            episodes=budget.episodes,
            sac_kwargs=budget.sac_kwargs,
            save_path=str(out / "agents" / agent_name(m)),
        )
        for m in demo_methods(env_id, delay)
    ]


def _score(env_id: str, budget: DemoBudget, results: dict[str, dict[str, Any]]) -> tuple[list[DemoRow], float, float]:
    """One row per method, normalised by uniform actions and delay-free SAC of the same run."""
    r_random = float(np.mean(random_returns(env_id, budget.episodes)))
    r_sac = float(np.mean(results["SAC (no delay)"]["returns"]))
    rows = [
        DemoRow(
            m,
            results[m]["returns"],
            normalized_return(float(np.mean(results[m]["returns"])), r_random, r_sac),
            results[m]["seconds_per_step"],
            results[m]["curve"],
        )
        for m in results
    ]
    return rows, r_random, r_sac


def learns_on(method: str) -> str:
    """What ``method``'s actor and critic learn on, in one line (the demo table's second column).

    >>> learns_on("SAC on DFBT belief")
    'the DFBT forecast of s_t / the same forecast, 1-step target'
    """
    return " / ".join(method_inputs(method))


def _print_table(
    console: Console, env_id: str, *, delay: int, budget: DemoBudget, rows: list[DemoRow], r_random: float, r_sac: float
) -> None:
    table = Table(
        title=f"{env_id}, Δ = {delay}: {budget.agent_steps} steps per agent, {budget.episodes} evaluation "
        "episodes (seeds 10000+)"
    )
    for column in ("method", "actor / critic learn on", "return", "normalised", "ms / step"):
        table.add_column(column, justify="left" if column in ("method", "actor / critic learn on") else "right")
    for r in rows:
        table.add_row(
            r.method,
            learns_on(r.method),
            f"{r.mean:.1f} ± {np.std(r.returns):.1f}",
            f"{r.normalized:.2f}",
            f"{1e3 * r.seconds_per_step:.1f}",
        )
    console.print(table)
    console.print(
        f"normalised = (R − R_random) / (R_sac − R_random), R_random = {r_random:.1f} (uniform actions), "
        f"R_sac = {r_sac:.1f} (delay-free SAC, same budget and seed)"
    )


def _train_all(job_list: list[dict[str, Any]], jobs: int, progress: bool) -> dict[str, dict[str, Any]]:
    """Run the jobs in ``jobs`` fresh processes (spawned: torch threads do not survive a fork) with one progress bar."""

    ctx = mp.get_context("spawn")
    total = sum(j["steps"] for j in job_list)
    with ctx.Manager() as manager, ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        queue = manager.Queue()
        futures = {pool.submit(_train_worker, job, queue): job["method"] for job in job_list}
        with tqdm(total=total, desc="agent env steps", unit="step", disable=not progress) as bar:
            while not all(f.done() for f in futures):
                try:
                    bar.update(queue.get(timeout=0.5))
                except Empty:  # nothing reported in this half second
                    pass
            while not queue.empty():
                bar.update(queue.get())
        return {method: f.result() for f, method in futures.items()}


def _write_results(
    out: Path,
    env_id: str,
    *,
    delay: int,
    budget: DemoBudget,
    rows: list[DemoRow],
    r_random: float,
    r_sac: float,
    forecast: ForecastCheck,
    total: float,
    stage_seconds: dict[str, float],
) -> None:
    """``demo.md`` (header and table), ``demo.csv`` and ``demo.png`` (curves, scores, belief error) in ``out``."""
    write_csv(
        out / "demo.csv",
        [
            dict(
                method=r.method,
                return_mean=f"{r.mean:.2f}",
                return_std=f"{np.std(r.returns):.2f}",
                normalized=f"{r.normalized:.4f}",
                ms_per_step=f"{1e3 * r.seconds_per_step:.2f}",
            )
            for r in rows
        ],
    )
    lines = header(
        f"sb3-dfbt demo: {env_id}, Δ = {delay}",
        f"data: {budget.random_steps} random + {budget.sac_data_steps} SAC-replay + {budget.policy_steps} policy "
        f"steps; DFBT pretrained for {budget.pretrain_updates} updates",
        f"agents: {budget.agent_steps} env steps each, SB3 SAC defaults (a tuned config: its own), "
        f"{budget.episodes} deterministic evaluation episodes",
        f"R_random = {r_random:.1f}, R_sac = {r_sac:.1f}; wall time {total:.0f} s "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in stage_seconds.items())})",
        command=command_line(),
        machine=machine_description(),
    )
    table = [
        {
            "method": r.method,
            "actor / critic learn on": learns_on(r.method),
            "return": f"{r.mean:.1f} ± {np.std(r.returns):.1f}",
            "normalised": f"{r.normalized:.2f}",
            "ms/step": f"{1e3 * r.seconds_per_step:.1f}",
        }
        for r in rows
    ]
    lines += markdown_table(table, align="llrrr")
    lines += [
        "",
        "DFBT forecast L1 by horizon: "
        + ", ".join(
            f"h{h} {forecast.l1('dfbt', h)} (no-change guess {forecast.l1('guess', h)})" for h in forecast.horizons
        ),
    ]
    write_markdown(out / "demo.md", lines)
    save_figure(_demo_figure(env_id, delay, rows, forecast), out / "demo.png")


def _demo_figure(env_id: str, delay: int, rows: list[DemoRow], forecast: ForecastCheck) -> Figure:
    fig = new_figure((15, 3.8))
    axes = fig.subplots(1, 3)
    plot_learning_curves(axes[0], {r.method: [r.curve] for r in rows}, reference="SAC (no delay)")
    axes[0].set(title=f"learning curves, {env_id} Δ = {delay}", xlabel="env steps", ylabel="return")
    axes[0].legend(fontsize=8)
    axes[1].bar([r.method for r in rows], [r.normalized for r in rows], color=[f"C{i}" for i in range(len(rows))])
    axes[1].axhline(1.0, color="k", linewidth=0.8, linestyle=":")
    axes[1].set(title="normalised return", ylabel="(R − R_random) / (R_sac − R_random)")
    axes[1].tick_params(axis="x", labelrotation=20)
    hs = forecast.horizons
    axes[2].plot(hs, [forecast.dfbt[h]["l1"] for h in hs], marker="o", label="DFBT")
    axes[2].plot(hs, [forecast.guess[h]["l1"] for h in hs], marker="o", linestyle="--", label="state does not change")
    axes[2].set(title="belief forecast error (held-out episodes)", xlabel="horizon", ylabel="L1")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
