"""Delayed control: DFBT-SAC against the baselines, normalised by delay-free SAC.

    python benchmarks/delayed_control.py                          # Pendulum-v1: Δ8, Δ16, U(1,16) both arrivals
    python benchmarks/delayed_control.py --steps 2000 --seeds 0   # quick look
    python benchmarks/delayed_control.py --env HalfCheetah-v5 --delays 32 1:32 --steps 20000 --pretrain-updates 10000

``--delays`` takes constant delays (``32``) and uniform ranges (``1:32`` is U(1,32)), and a
range may name its arrival mode: ``1:32/ordered`` or ``1:32/independent`` (the paper's
protocol). A range without one uses ``--arrival`` (ordered by default). One invocation can
mix them: ``--delays 8 16 1:16 1:16/independent`` gives the rows ``8``, ``16``,
``U(1,16) ordered`` and ``U(1,16) independent``.

Methods (same SB3 SAC settings, budget and seeds): DFBT-SAC (N=8) with the actor learning on
forecasts (``actor_input="forecast"``, the paper) and on the inputs the agent acted on
(``"acted"``), DFBT-SAC(1), A-SAC (SAC on the flattened augmented state), BPQL, SAC on a
recursive belief (RecursiveMLP) and SAC on the DFBT belief, plus delay-free SAC, which gives
the reference R_sac. ``transitions/step`` is the replay transitions the delay-free critic
(DFBT-SAC, BPQL) stored per env step. For each (delay, seed), DFBT-SAC (forecast) and A-SAC
are started together (with ``--jobs`` ≥ 2), so their wall times per step are measured side by
side; the table ends with that ratio per delay, for both DFBT-SAC modes.

Beliefs: unless ``--dfbt``/``--recursive`` name checkpoints, both are pretrained on the
task's mixed dataset (``belief_accuracy.py`` collects it) for a fixed ``--pretrain-updates``
(no wall-clock budget), with a test split of whole episodes held out from training and
checkpoint selection. The time pretraining took is kept in a JSON next to the checkpoint.
Before any agent uses a belief, it must beat the "state does not change" guess (L1) at every
horizon 1..H it serves, on those test episodes; otherwise the script stops and names the
checkpoint and the horizons. The table's header lists each belief's L1 per horizon beside
the guess's.

Every finished run is saved under ``--runs`` (one JSON each, written atomically; the default
folder is committed with the results) and reused when the same command runs again, so a long
comparison can be stopped, resumed in another session, or split over processes with
``--methods``; the tables are rebuilt from all saved runs. Evaluation: deterministic actions
in the delayed env, seeds 10000+, never the training seeds. Writes
``results/delayed_control_<env>.{md,csv}``, learning curves ``results/delayed_control_<env>.png``
and the references ``results/references.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from belief_accuracy import ensure_dataset  # a sibling script: Python puts benchmarks/ on sys.path to run one
from tqdm.auto import tqdm

from sb3_dfbt.belief import load_belief
from sb3_dfbt.belief.evaluate import check_beats_no_change, held_out_split
from sb3_dfbt.belief.pretrain import recorded_path
from sb3_dfbt.cli import main as cli
from sb3_dfbt.cli import parse_delay_arg
from sb3_dfbt.data import WindowDataset, load_episodes
from sb3_dfbt.evaluation import normalized_return, random_returns, save_references
from sb3_dfbt.evaluation.methods import (
    HALFCHEETAH_D32_CANDIDATES,
    NEEDS_BELIEF,
    NO_DELAY,
    TARGET_VARIANTS,
    study_candidate,
    train_and_evaluate,
)
from sb3_dfbt.evaluation.methods import METHODS as ALL_METHODS
from sb3_dfbt.files import write_text_atomic
from sb3_dfbt.report import (
    header,
    learning_curve_figure,
    machine_description,
    markdown_table,
    save_figure,
    script_command,
    slug,
    utc_date,
    write_csv,
    write_markdown,
)

HERE = Path(__file__).resolve().parent

RESULTS = HERE / "results"
#: The compared methods (the table needs all of them): the methods of sb3_dfbt.evaluation.methods but
#: "DFBT-SAC" (the class default, which is one of the two explicit actor inputs), the no-delay ones ("SAC (no
#: delay)" is R_sac), and those only the paper matrix runs (benchmarks/paper_matrix.py: ADRL, the other beliefs,
#: fine-tuning, the HalfCheetah study's candidates), and the target variants of issue #30 (measured in studies of
#: their own; --methods runs them).
PAPER_MATRIX_ONLY = (
    "ADRL",
    "DFBT-SAC (fine-tuned)",
    "SAC on GRU belief",
    "SAC on AR belief",
    *map(study_candidate, HALFCHEETAH_D32_CANDIDATES),
)
METHODS = [m for m in ALL_METHODS if m not in ("DFBT-SAC", *NO_DELAY, *PAPER_MATRIX_ONLY, *TARGET_VARIANTS)]
CHOICES = [m for m in ALL_METHODS if m not in NO_DELAY]  # the methods a delay setting applies to
#: Measured side by side: started together for each (delay, seed).
PAIR = ("DFBT-SAC (forecast)", "A-SAC")
DFBT_MODES = ("DFBT-SAC (forecast)", "DFBT-SAC (acted)")
BELIEF_MODELS = {
    "dfbt": ("dfbt", "DFBT"),
    "recursive": ("mlp", "RecursiveMLP"),
    "rnn": ("rnn", "RecurrentBelief"),
    "ar": ("ar", "AutoregressiveTransformer"),
}
TEST_FRACTION = 0.1
VAL_FRACTION = 0.1


def delay_label(delay) -> str:
    """``8``, ``U(1,16)`` or ``none``: the delay alone (as in the run files' names)."""
    return "none" if delay is None else str(delay) if isinstance(delay, int) else f"U({delay[0]},{delay[1]})"


def setting_label(delay, arrival: str) -> str:
    """A table row's delay: ``8``, or ``U(1,16) ordered`` / ``U(1,16) independent``."""
    return delay_label(delay) if delay is None or isinstance(delay, int) else f"{delay_label(delay)} {arrival}"


def parse_delay_spec(text: str):
    """``8`` -> (8, None); ``1:16`` -> ((1, 16), None); ``1:16/independent`` -> ((1, 16), "independent")."""
    body, sep, arrival = text.partition("/")
    delay = parse_delay_arg(body)
    if delay == 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the delay-free reference always runs; give delays >= 1")
    if sep:
        if arrival not in ("ordered", "independent"):
            raise argparse.ArgumentTypeError(f"{text!r}: the arrival mode after '/' is 'ordered' or 'independent'")
        if isinstance(delay, int):
            raise argparse.ArgumentTypeError(f"{text!r}: a constant delay has a single arrival mode; write {body}")
    return delay, (arrival or None)


def run_one(
    env_id: str,
    method: str,
    delay,
    arrival: str,
    seed: int,
    steps: int,
    eval_every: int,
    episodes: int,
    beliefs: dict[str, str],
    cache: Path,
):
    """Train one agent with a learning curve; save and return its final evaluation (runs in a worker)."""
    th.set_num_threads(1)
    started = time.time()
    result = train_and_evaluate(
        env_id, method, delay, seed, steps, beliefs=beliefs, arrival=arrival, eval_every=eval_every, episodes=episodes
    )
    result.update(
        delay=delay_label(delay),
        setting=setting_label(delay, arrival),
        eval_every=eval_every,
        episodes=episodes,
        beliefs={k: Path(v).name for k, v in beliefs.items()} if method in NEEDS_BELIEF else {},
        started_at=started,
        finished_at=time.time(),
    )
    write_text_atomic(cache, json.dumps(result, indent=1))
    return result


def pretrain(
    dataset_id: str,
    root: Path,
    kind: str,
    horizon: int,
    updates: int,
    threads: int,
    out: Path,
    seed: int,
    config: dict[str, Any] | None = None,
) -> str:
    """A belief checkpoint pretrained for ``updates`` updates (reused when present), with a JSON of how it was made.

    ``config`` is the model's config beyond its defaults (``sb3-dfbt pretrain --config``)."""
    info = out.with_suffix(".json")
    if not out.is_file():
        model = BELIEF_MODELS[kind][0]
        argv = [
            "pretrain",
            "--dataset",
            dataset_id,
            "--root",
            str(Path(root).resolve()),  # the checkpoint records it: a relative root works only from this folder
            "--model",
            model,
            "--horizon",
            str(horizon),
            "--updates",
            str(updates),
            "--val-fraction",
            str(VAL_FRACTION),
            "--test-fraction",
            str(TEST_FRACTION),
            "--threads",
            str(threads),
            "--seed",
            str(seed),
            "--out",
            str(out),
            "--resume",  # a long pretraining (the AR belief: hours) that is stopped goes on when run again
        ]
        if config:
            argv += ["--config", *(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in config.items())]
        start = time.perf_counter()
        cli(argv)  # no --minutes: the update count alone ends training
        seconds = time.perf_counter() - start
        write_text_atomic(
            info,
            json.dumps(
                dict(
                    checkpoint=out.name,
                    model=model,
                    dataset=dataset_id,
                    horizon=horizon,
                    updates=updates,
                    seed=seed,
                    threads=threads,
                    val_fraction=VAL_FRACTION,
                    test_fraction=TEST_FRACTION,
                    wall_seconds=round(seconds, 1),
                    # as run from the working folder: no absolute folder of this machine in a committed file
                    command="sb3-dfbt " + " ".join(map(recorded_path, argv)),
                    machine=machine_description(versions=["torch"]),
                    date=utc_date(),
                ),
                indent=1,
            )
            + "\n",
        )
    return str(out)


def check_belief(path: str, horizon: int, data_root: Path | None = None) -> dict:
    """Score a checkpoint against the no-change guess at horizons 1..horizon on its held-out episodes.

    The dataset is read from the root recorded in the checkpoint, or from ``data_root`` where that root
    is not on this machine (a checkpoint carried to another one). Stops the script if it loses at any horizon.
    """

    model = load_belief(path)
    meta = model.checkpoint_metadata
    if not meta.get("dataset"):
        raise SystemExit(f"{path}: no dataset recorded in the checkpoint, so it cannot be checked on held-out episodes")
    root = meta.get("dataset_root")
    if data_root is not None and (root is None or not Path(root).is_dir()):
        root = str(data_root)
    episodes, _ = load_episodes(meta["dataset"], root=root)
    try:
        _, held, split = held_out_split(meta, episodes)
    except ValueError as err:  # a dataset collected again under the checkpoint's id
        raise SystemExit(f"{path}: {err}") from None
    if not held:
        raise SystemExit(f"{path}: its dataset split has no held-out episodes to check it on")
    try:
        errors = check_beats_no_change(
            model, WindowDataset(held, horizon), range(1, horizon + 1), n_windows=10**9, name=path
        )
    except ValueError as err:
        raise SystemExit(f"belief check failed: {err}") from None
    info_path = Path(path).with_suffix(".json")
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    return dict(
        path=path,
        model=type(model).__name__,
        dataset=meta["dataset"],
        split=split,
        episodes=len(held),
        steps=sum(len(e) for e in held),
        best_update=meta.get("updates"),
        info=info,
        split_key=(
            meta["dataset"],
            meta.get("val_fraction", 0.1),
            meta.get("test_fraction", 0.0),
            meta.get("split_seed", 0),
            # the data's fingerprint: a dataset collected again has its own no-change row
            *([meta["dataset_sha256"]] if "dataset_sha256" in meta else []),
        ),
        errors={h: errors[h] for h in sorted(errors)},
    )


def counted(n: int, noun: str) -> str:
    """``1 run``, ``2 runs``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def shown_horizons(horizon: int) -> list[int]:
    return sorted({2**j for j in range(horizon.bit_length()) if 2**j <= horizon} | {horizon})


def belief_section(checks: dict[str, dict], horizon: int) -> list[str]:
    if not checks:  # only belief-free methods
        return []
    hs = shown_horizons(horizon)
    rows, guessed = [], set()
    for key, c in checks.items():
        kind = c.get("kind", key)  # keyed by kind, or by any label where one kind has several checkpoints
        name = BELIEF_MODELS[kind][1] if kind in BELIEF_MODELS else kind
        held = f"{c['episodes']} ({c['split']} split of `{c['dataset']}`" + (
            ", also used to pick the checkpoint)" if c["split"] != "test" else ")"
        )
        if c["split_key"] not in guessed:
            guessed.add(c["split_key"])
            rows.append(
                {
                    "belief": "state does not change",
                    "checkpoint": None,
                    "pretraining": None,
                    "held-out episodes": held,
                    **{f"L1@{h}": c["errors"][h]["no_change"] for h in hs},
                }
            )
        info = c["info"]
        if info:
            threads = counted(info["threads"], "thread")
            how = (
                f"{info['updates']} updates in {info['wall_seconds']:.0f} s ({threads}), "
                f"best at update {c['best_update']}"
            )
        else:
            how = "given" + (f", best at update {c['best_update']}" if c["best_update"] is not None else "")
        rows.append(
            {
                "belief": name,
                "checkpoint": c.get("label", f"`{Path(c['path']).name}`"),
                "pretraining": how,
                "held-out episodes": held,
                **{f"L1@{h}": c["errors"][h]["model"] for h in hs},
            }
        )
    return [
        'Beliefs: before any agent used them, each beat the "state does not change" guess on L1 at every horizon '
        f"1..{horizon} on held-out whole episodes (L1: mean absolute forecast error over state dims, raw units):",
        "",
        *markdown_table(rows, align="llll" + "r" * len(hs)),
    ]


def overlap(a: dict, b: dict) -> float | None:
    """Share of the longer of two runs' wall time during which both ran (None for runs saved without times)."""
    if not all(k in r for r in (a, b) for k in ("started_at", "finished_at")):
        return None
    both = min(a["finished_at"], b["finished_at"]) - max(a["started_at"], b["started_at"])
    longest = max(a["finished_at"] - a["started_at"], b["finished_at"] - b["started_at"])
    return max(0.0, both) / longest if longest > 0 else None


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument(
        "--delays",
        type=parse_delay_spec,
        nargs="+",
        default=[(8, None), (16, None), ((1, 16), None), ((1, 16), "independent")],
        help="constant (32), range (1:32, arrival from --arrival) or range with arrival (1:32/independent)",
    )
    parser.add_argument(
        "--arrival",
        choices=["ordered", "independent"],
        default="ordered",
        help="arrival mode for ranges that name none",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=CHOICES,
        default=METHODS,
        help="train only these (to split a comparison over processes); the tables need all the default ones",
    )
    parser.add_argument("--steps", type=int, default=10_000, help="env steps per run")
    parser.add_argument("--eval-every", type=int, default=2_000)
    parser.add_argument("--episodes", type=int, default=10, help="final evaluation episodes")
    parser.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="runs at once, one thread each (≥ 2 measures DFBT-SAC and A-SAC side by side)",
    )
    parser.add_argument("--dfbt", type=Path, help="DFBT checkpoint (default: pretrain one)")
    parser.add_argument("--recursive", type=Path, help="RecursiveMLP checkpoint (default: pretrain one)")
    parser.add_argument(
        "--pretrain-updates", type=int, default=3_000, help="gradient updates per pretrained belief (no time budget)"
    )
    parser.add_argument(
        "--pretrain-threads", type=int, default=2, help="torch threads for pretraining (recorded with its time)"
    )
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument(
        "--runs",
        type=Path,
        default=RESULTS / "delayed_control",
        help="saved runs and belief checkpoints (the default folder is committed, *.pt excepted)",
    )
    parser.add_argument("--results", type=Path, default=RESULTS, help="where tables, plots and references go")
    return parser.parse_args()


def prepare_beliefs(args: argparse.Namespace, horizon: int, runs: Path) -> tuple[dict[str, str], dict[str, dict]]:
    """The checkpoints the methods act on (pretrained unless given), each checked against the no-change guess."""
    kinds = sorted({NEEDS_BELIEF[m] for m in args.methods if m in NEEDS_BELIEF})
    given = {"dfbt": args.dfbt, "recursive": args.recursive}
    dataset_id = ensure_dataset(args.env, args.data_root, 0) if any(given[k] is None for k in kinds) else None
    beliefs = {
        k: str(given[k])
        if given[k]
        else pretrain(
            dataset_id,
            args.data_root,
            k,
            horizon,
            args.pretrain_updates,
            args.pretrain_threads,
            runs / f"{BELIEF_MODELS[k][0]}-h{horizon}-u{args.pretrain_updates}.pt",
            0,
        )
        for k in kinds
    }
    checks = {k: check_belief(beliefs[k], horizon, args.data_root) for k in kinds}
    for c in checks.values():
        if c["info"]:  # keep the check's numbers next to the checkpoint, with how it was made
            save_check(c)
    return beliefs, checks


def save_check(c: dict) -> None:
    held_out = {
        "split": c["split"],
        "episodes": c["episodes"],
        "horizons": list(c["errors"]),
        "l1": [c["errors"][h]["model"] for h in c["errors"]],
        "no_change_l1": [c["errors"][h]["no_change"] for h in c["errors"]],
    }
    info = Path(c["path"]).with_suffix(".json")
    write_text_atomic(info, json.dumps({**c["info"], "held_out_check": held_out}, indent=1) + "\n")


def queue_runs(
    args: argparse.Namespace, settings: list, beliefs: dict[str, str], runs: Path
) -> tuple[list[dict], deque]:
    """The saved runs (reused) and the queue of the others.

    Per (delay, seed), DFBT-SAC (forecast) and A-SAC as a pair, then the other methods; the delay-free
    references last (a pair waits for two free workers, so nothing before the first pair may hold one).
    """

    def job(method, delay, arrival, seed):
        cache = runs / "agents" / f"{slug(method)}_{slug(delay_label(delay))}_{arrival}_s{seed}_{args.steps}steps.json"
        return (
            args.env,
            method,
            delay,
            arrival,
            seed,
            args.steps,
            args.eval_every,
            args.episodes,
            {k: beliefs[k] for k in ([NEEDS_BELIEF[method]] if method in NEEDS_BELIEF else [])},
            cache,
        )

    groups = []
    for d, a in settings:
        for s in args.seeds:
            groups.append([job(m, d, a, s) for m in PAIR if m in args.methods])
            groups += [[job(m, d, a, s)] for m in args.methods if m not in PAIR]
    groups += [[job("SAC (no delay)", None, "ordered", s)] for s in args.seeds]
    results, todo = [], deque()
    for group in groups:
        fresh = []
        for j in group:
            if j[-1].is_file():
                results.append(reused_run(args, j))
            else:
                fresh.append(j)
        if fresh:
            todo.extend([fresh] if args.jobs >= 2 and len(fresh) > 1 else [[j] for j in fresh])
    return results, todo


def reused_run(args: argparse.Namespace, j: tuple) -> dict:
    """A saved run, refused if it was made with other settings than this command's."""
    cache = j[-1]
    r = json.loads(cache.read_text())
    want = dict(eval_every=args.eval_every, episodes=args.episodes, beliefs={k: Path(v).name for k, v in j[-2].items()})
    clash = {k: (r[k], v) for k, v in want.items() if k in r and r[k] != v}
    if clash:
        raise SystemExit(
            f"{cache} was saved with other settings (saved, now): {clash}; "
            "use another --runs folder, or delete the file to run it again"
        )
    return r


def train_queue(todo: deque, jobs: int) -> list[dict]:
    """Run the queue, ``jobs`` at once; a pair starts only when two workers are free, so its runs run together."""
    results = []
    with (
        ProcessPoolExecutor(max_workers=jobs) as pool,
        tqdm(total=sum(map(len, todo)), desc="training agents") as bar,
    ):
        running = set()
        while todo or running:
            while todo and len(running) + len(todo[0]) <= max(jobs, 1):
                running |= {pool.submit(run_one, *j) for j in todo.popleft()}
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                results.append(fut.result())
                bar.update(1)
    return results


def main() -> None:
    args = parse_args()
    results_dir = args.results
    results_dir.mkdir(parents=True, exist_ok=True)
    settings = list(
        dict.fromkeys((d, a or (args.arrival if isinstance(d, tuple) else "ordered")) for d, a in args.delays)
    )
    labels = [setting_label(d, a) for d, a in settings]
    horizon = max(d if isinstance(d, int) else d[1] for d, _ in settings)
    runs = args.runs / slug(args.env)
    beliefs, checks = prepare_beliefs(args, horizon, runs)
    print("\n".join(belief_section(checks, horizon)))
    results, todo = queue_runs(args, settings, beliefs, runs)
    print(f"{len(results)} runs reused from {runs / 'agents'}, {sum(map(len, todo))} to train")
    results += train_queue(todo, args.jobs)
    if not set(METHODS) <= set(args.methods):
        print(
            f"runs saved in {runs / 'agents'}; run again with all of {METHODS} (the default --methods) "
            "to build the tables"
        )
        return
    write_report(args, results, labels, checks, horizon)


def _row_label(r: dict) -> str:
    """A run's setting; runs saved before "setting" was recorded have the bare delay label and the arrival."""
    return r.get("setting") or (f"{r['delay']} {r['arrival']}" if r["delay"].startswith("U(") else r["delay"])


def _runs_of(results: list[dict], method: str, label: str | None) -> list[dict]:
    """The runs of ``method`` at the setting ``label`` (every run of the delay-free reference)."""
    return [r for r in results if r["method"] == method and (method == "SAC (no delay)" or _row_label(r) == label)]


def write_report(
    args: argparse.Namespace, results: list[dict], labels: list[str], checks: dict[str, dict], horizon: int
) -> None:
    """References, table, CSV and learning curves from every run of this comparison."""
    results_dir = args.results
    shown = METHODS + [m for m in args.methods if m not in METHODS]
    sac = _runs_of(results, "SAC (no delay)", None)
    r_sac = float(np.mean([np.mean(r["returns"]) for r in sac]))
    rand = random_returns(args.env, args.episodes)
    r_random = float(np.mean(rand))
    command = script_command(__file__)
    machine = machine_description(versions=["torch"])
    save_references(
        results_dir / "references.json",
        args.env,
        rand,
        [float(np.mean(r["returns"])) for r in sac],
        dict(
            command=command,
            steps=args.steps,
            seeds=args.seeds,
            episodes=args.episodes,
            protocol="deterministic actions, seeds 10000+",
            sac="SB3 SAC defaults",
            machine=machine,
        ),
    )
    rows = summary_rows(results, labels, shown, r_random, r_sac)
    stem = results_dir / f"delayed_control_{slug(args.env)}"
    write_csv(stem.with_suffix(".csv"), rows)
    lines = report_lines(args, rows, checks, horizon, r_random, r_sac, command, machine)
    lines += timing_lines(args, results, labels, rows)
    write_markdown(stem.with_suffix(".md"), lines)
    fig = learning_curve_figure(
        {
            f"{args.env}, delay {label}": {
                m: [r["curve"] for r in _runs_of(results, m, label)] for m in shown + ["SAC (no delay)"]
            }
            for label in labels
        },
        reference="SAC (no delay)",
        ylabel="return (3 eval episodes)",
    )
    save_figure(fig, stem.with_suffix(".png"))
    print("\n".join(lines))


def summary_rows(results: list[dict], labels: list[str], shown: list[str], r_random: float, r_sac: float) -> list[dict]:
    """One row per (setting, method): normalised return, time and transitions per step, over the seeds."""
    rows = []
    for label in labels:
        for m in shown + ["SAC (no delay)"]:
            rs = _runs_of(results, m, label)
            norm = [normalized_return(float(np.mean(r["returns"])), r_random, r_sac) for r in rs]
            tps = [r.get("transitions_per_step") for r in rs]
            rows.append(
                dict(
                    delay=label,
                    method=m,
                    seeds=len(rs),
                    return_mean=float(np.mean([np.mean(r["returns"]) for r in rs])),
                    norm_mean=float(np.mean(norm)),
                    norm_std=float(np.std(norm)),
                    ms_per_step=1e3 * float(np.mean([r["seconds_per_step"] for r in rs])),
                    transitions_per_step=float(np.mean(tps)) if tps and all(t is not None for t in tps) else None,
                )
            )
    return rows


def report_lines(
    args: argparse.Namespace,
    rows: list[dict],
    checks: dict[str, dict],
    horizon: int,
    r_random: float,
    r_sac: float,
    command: str,
    machine: str,
) -> list[str]:
    """The report's header, its belief section and the table of ``rows``."""
    lines = header(
        f"Delayed control on {args.env}",
        f"{args.steps} env steps per run, SB3 SAC defaults for every method, seeds {args.seeds}; "
        f"runs at once: {args.jobs} (one thread each)",
        "delays: Δ constant, or U(low,high) with ordered arrival (each state its own latency, the freshest arrived "
        "state is seen) or independent arrival (the paper's protocol: a fresh d_t each step); the two are different "
        "tasks",
        f"final score: {args.episodes} deterministic episodes on seeds 10000+; R_random = {r_random:.1f} (uniform "
        f"actions), R_sac = {r_sac:.1f} (delay-free SAC, same budget and seeds)",
        "ms/step: training wall time per env step (gradient step included), mean over seeds; transitions/step: replay "
        "transitions stored per env step by the delay-free critic (DFBT-SAC, BPQL), mean over seeds",
        command=command,
        machine=machine,
    )
    lines += [*belief_section(checks, horizon), ""]
    lines += markdown_table(
        [
            {
                "delay": r["delay"],
                "method": r["method"],
                "normalised return (mean ± std over seeds)": f"{r['norm_mean']:.2f} ± {r['norm_std']:.2f}",
                "return": r["return_mean"],
                "ms/step": r["ms_per_step"],
                "transitions/step": r["transitions_per_step"],
            }
            for r in rows
        ],
        align="lllrrr",
        formats={"return": ".1f", "ms/step": ".1f", "transitions/step": ".2f"},
    )
    return lines


def timing_lines(args: argparse.Namespace, results: list[dict], labels: list[str], rows: list[dict]) -> list[str]:
    """DFBT-SAC's wall time per env step against A-SAC's, per setting, and how long each pair ran side by side."""
    runs_of = functools.partial(_runs_of, results)
    ms = {(r["delay"], r["method"]): r["ms_per_step"] for r in rows}
    together = (
        "were started together, so they ran side by side"
        if args.jobs >= 2
        else "ran one after the other (--jobs 1), so not side by side"
    )
    lines = [
        "",
        "Wall time per env step of DFBT-SAC against plain SAC on the same delayed env (A-SAC). For each (delay, seed), "
        f"DFBT-SAC (forecast) and A-SAC {together}; DFBT-SAC (acted) ran in the same queue, beside other runs:",
        "",
    ]
    for label in labels:
        shares = [
            overlap(a, b)
            for s in args.seeds
            for a in runs_of(PAIR[0], label)
            if a["seed"] == s
            for b in runs_of(PAIR[1], label)
            if b["seed"] == s
        ]
        shares = [x for x in shares if x is not None]
        side = f"; the pair ran side by side for {100 * np.mean(shares):.0f}% of its wall time" if shares else ""
        lines.append(
            f"- {label}: "
            + ", ".join(
                f"{m} {ms[(label, m)] / ms[(label, 'A-SAC')]:.2f}× ({ms[(label, m)]:.1f} vs "
                f"{ms[(label, 'A-SAC')]:.1f} ms)"
                for m in DFBT_MODES
            )
            + side
        )
    return lines


if __name__ == "__main__":
    main()
