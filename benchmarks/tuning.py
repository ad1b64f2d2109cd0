"""DFBT-SAC's Optuna studies, run through rl-zoo3 (issue #30): run a study, report it, check its best config.

Each study is ``python -m rl_zoo3.train --algo dfbt_sac ... -optimize`` on a journal file that every worker
shares (one worker per core), committed as ``results/tuning/<study>/study.log``: open it with
``optuna.load_study(study_name=..., storage=JournalStorage(JournalFileBackend(path)))`` or ``optuna-dashboard``::

    OMP_NUM_THREADS=1 python benchmarks/tuning.py run pendulum-d16 --workers 2
    python benchmarks/tuning.py report pendulum-d16
    OMP_NUM_THREADS=1 python benchmarks/tuning.py check pendulum-d16 --jobs 2

``run`` is resumable: a study stops at its trial count (``--max-total-trials``), and trials left running by a
killed worker are marked failed before new workers start (they are retried as new trials). The sampler is
rl-zoo3's TPE with its median pruner after 10 start-up trials (no pruner for halfcheetah-d32, whose early
evaluations rank configs no better than chance: see its ``Study``). The search space is
``sb3_dfbt.zoo.samplers.sample_dfbt_sac_params``: rl-zoo3's SAC knobs plus ``n_steps`` in 1..min(Δ, 16),
``n_step_correction``, ``actor_input``, the actor's learning-rate ratio and ``policy_delay``.

``report`` writes the trials (``trials.csv``), the best ones and the winning config as a ``hyperparams/``
entry (``<study>.md``), the parameters' importance (Optuna's PED-ANOVA, which needs no scikit-learn) and the
objective against ``n_steps`` (``importance.png``, ``n_steps.png``).

``budget`` says why a reduced budget ranks like the full one: Spearman's ρ over the paper matrix's finished cells
between the score at each budget and the score at 50k (``budget.md``).

``check`` trains the best trial's config (or ``--trial N``'s) and the config the study started from, each as
rl-zoo3 ran it (the yml entry with the trial's parameters over it), with
:func:`sb3_dfbt.evaluation.methods.train_and_evaluate` on seeds the study never trained on (1000+; the workers'
seeds start at ``WORKER_SEEDS``), beside SAC on the same belief and delay-free SAC on the same seeds and budget,
and scores them normalised: (R − R_random) / (R_sac − R_random). HalfCheetah's check runs at the paper matrix's
protocol (50k steps, 5000 random steps first). Each finished run is a JSON in ``check/``; the same command skips
it, and a killed run resumes from its last segment (git-ignored). ``check --table-only`` trains nothing: it tables
the seeds that every config has finished, for a look at a check still under way.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from matrix.plan import PHASES, Budget, planned_runs, saved_results  # benchmarks/ is on sys.path to run a script

from sb3_dfbt.evaluation import normalized_return, random_returns
from sb3_dfbt.files import exclusive_lock, write_text_atomic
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
from sb3_dfbt.wrappers.delay import Arrival, DelaySpec

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
FOLDER = HERE / "results" / "tuning"
SCRATCH = HERE / "runs" / "tuning"  # the zoo's own logs and saved trial agents: git-ignored
CONFIG = ROOT / "hyperparams" / "dfbt_sac.yml"
CHECK_SEEDS = (1000, 1001, 1002, 1003, 1004)
#: The first seed of a study's workers (their TPE's and, through rl-zoo3, their envs'): far from ``CHECK_SEEDS`` and
#: from the paper matrix's 0–2, which check candidates at 50k. Earlier runs used 0, 1, 100, ... and 700, 1600.
WORKER_SEEDS = 1_000_000
REFERENCE = "SAC (no delay)"  # R_sac: delay-free SAC, same seeds and budget
BELIEF_SAC = "SAC on DFBT belief"  # SB3 SAC acting on the same DFBT belief (SB3 defaults)
#: What a config's yml entry holds that is not an algorithm argument.
NOT_ALGO_KWARGS = ("n_timesteps", "policy", "env_wrapper", "normalize", "frame_stack", "callback", "n_envs")


@dataclass(frozen=True)
class Study:
    """One study: the zoo env id (and env kwargs) it tunes, and the budget of each trial."""

    env_id: str
    base_env: str
    delay: DelaySpec
    belief: str  # committed, relative to the repository
    trials: int
    steps: int
    arrival: Arrival = "ordered"
    n_evaluations: int = 3
    eval_episodes: int = 10
    env_kwargs: dict[str, str] = field(default_factory=dict)  # rl-zoo3's --env-kwargs, as it parses them
    #: The shipped config in the sampler's own parameters, enqueued as trial 0, so the study measures the default too.
    shipped_params: dict[str, Any] | None = None
    #: rl-zoo3's ``--pruner``: ``"median"`` (its median pruner, from the first evaluation on) or ``"none"``.
    pruner: str = "median"
    #: ``check``'s budget (``None``: the trials' own) and the SAC settings under every checked config (the
    #: references' protocol), and its learning-curve interval, which is also where a killed check run resumes from.
    check_steps: int | None = None
    check_sac_kwargs: dict[str, Any] = field(default_factory=dict)
    check_eval_every: int = 2_000

    def zoo_args(self, storage: Path, name: str, log_folder: Path, seed: int) -> list[str]:
        args = [
            "--algo", "dfbt_sac", "--env", self.env_id, "--conf-file", str(CONFIG), "-n", str(self.steps),
            "-optimize", "--max-total-trials", str(self.trials), "--n-jobs", "1",
            "--sampler", "tpe", "--pruner", self.pruner, "--n-startup-trials", "10",
            "--n-evaluations", str(self.n_evaluations), "--eval-episodes", str(self.eval_episodes),
            "--storage", str(storage), "--study-name", name, "--log-folder", str(log_folder),
            "--seed", str(seed), "--no-optim-plots",
        ]  # fmt: skip
        if self.env_kwargs:
            args += ["--env-kwargs", *(f"{k}:{v}" for k, v in self.env_kwargs.items())]
        return args


PENDULUM_BELIEF = "benchmarks/results/dfbt_sac_variants/pendulum-v1/dfbt-h16-u3000.pt"
#: hyperparams/dfbt_sac.yml's Pendulum Δ16 entry before tuning (N = 1, the actor on what it acted on, lr 1e-3 and
#: SB3's SAC defaults) in the sampler's parameters: γ 0.99, batch 2^8, train_freq 1, τ 0.005, [256, 256].
PENDULUM_SHIPPED = dict(
    one_minus_gamma=0.01, batch_size_pow=8, learning_rate=1e-3, train_freq=1, tau=0.005, net_arch="medium",
    n_steps=1, n_step_correction=None, actor_input="acted", actor_lr_ratio=1.0, policy_delay=1,
)  # fmt: skip
HALFCHEETAH_BELIEF = "benchmarks/results/paper_matrix/halfcheetah-v5/dfbt-h32-u20000.pt"
#: hyperparams/dfbt_sac.yml's MuJoCo entry (the paper's: N = 8, actor on forecasts, critic lr 1e-3, actor 0.3 of it,
#: policy_delay 2, γ 0.99, batch 2^8, τ 0.005, [256, 256]) in the sampler's parameters.
HALFCHEETAH_SHIPPED = dict(
    one_minus_gamma=0.01, batch_size_pow=8, learning_rate=1e-3, train_freq=1, tau=0.005, net_arch="medium",
    n_steps=8, n_step_correction=None, actor_input="forecast", actor_lr_ratio=0.3, policy_delay=2,
)  # fmt: skip
#: The HalfCheetah study's budget: 25k env steps (5000 random, then 20k updates), half the matrix's 50k. ``budget``
#: measures how it ranks like 50k: over the matrix's 33 finished cells, ρ = 0.90 between the score at 25k and at
#: 50k (0.69 at 20k). Among the 9 DFBT-SAC cells alone, whose scores lie within each other's spread, ρ is 0.32 and
#: reaches 0.8 only at 35k, so the winner is checked at the full 50k (the matrix's phase 3), never trusted on its own.
HALFCHEETAH_STEPS = 25_000
MATRIX_RESULTS = HERE / "results" / "paper_matrix"
STUDIES = {
    # The demo's setting: Δ16, 6000 steps, the variants' 3000-update DFBT belief.
    "pendulum-d16": Study(
        "Pendulum-Delay16-v1",
        "Pendulum-v1",
        16,
        PENDULUM_BELIEF,
        trials=40,
        steps=6_000,
        shipped_params=PENDULUM_SHIPPED,
    ),
    # The paper's stochastic protocol at the demo's scale: U(1, 16), each state's delay drawn on its own.
    "pendulum-u1to16-independent": Study(
        "Pendulum-DelayU1to16-v1",
        "Pendulum-v1",
        (1, 16),
        PENDULUM_BELIEF,
        trials=40,
        steps=6_000,
        arrival="independent",
        env_kwargs={"arrival": "'independent'"},
        shipped_params=PENDULUM_SHIPPED,
    ),
    # The paper's protocol at a reduced budget: HalfCheetah-v5 Δ32, the matrix's regenerated DFBT checkpoint, the
    # yml's MuJoCo settings for everything the sampler leaves alone (5000 random steps, policy_delay_mode catch_up).
    "halfcheetah-d32": Study(
        "HalfCheetah-Delay32-v5",
        "HalfCheetah-v5",
        32,
        HALFCHEETAH_BELIEF,
        trials=20,
        steps=HALFCHEETAH_STEPS,
        eval_episodes=5,  # 1000-step episodes; HalfCheetah's return varies little between start states
        shipped_params=HALFCHEETAH_SHIPPED,
        # No pruning from trial 16 on. The median pruner may stop a trial at its first evaluation (8.3k steps, 3.3k
        # updates) and its second (16.7k), where budget.md ranks the matrix's DFBT-SAC cells no better than chance
        # (ρ 0.23 at 10k, 0.08 at 15k). It pruned trials 13 and 14 there. Trial 8 (1034 at 25k) read −76 and −139 at
        # those two.
        pruner="none",
        # The winner is checked at the paper matrix's protocol: 50k steps, 5000 random steps first, a curve point
        # every 5000 (check_table then compares it with the matrix's own cells).
        check_steps=50_000,
        check_sac_kwargs={"learning_starts": 5000},
        check_eval_every=5_000,
    ),
}


def storage_of(name: str) -> Path:
    return FOLDER / name / "study.log"


def journal(name: str):
    """The study's shared Optuna journal (``study.log``)."""
    import optuna

    return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage_of(name))))


def load_study(name: str):
    import optuna

    return optuna.load_study(study_name=name, storage=journal(name))


def started_study(name: str):
    """The study, or None where its journal or the study in it does not exist yet."""
    if not storage_of(name).exists():
        return None
    try:
        return load_study(name)
    except KeyError:  # the file exists but no study was created in it yet
        return None


def yml_entry(env_id: str) -> dict[str, Any]:
    entries = yaml.safe_load(CONFIG.read_text())
    if env_id not in entries:
        raise SystemExit(f"{CONFIG.name} has no {env_id!r} entry: add one before tuning it")
    return dict(entries[env_id])


def belief_name(env_id: str) -> str:
    """The checkpoint path the yml entry's BeliefObservation names (relative to where the zoo runs)."""
    for wrapper in yml_entry(env_id).get("env_wrapper", []):
        if isinstance(wrapper, dict) and "sb3_dfbt.BeliefObservation" in wrapper:
            return str(wrapper["sb3_dfbt.BeliefObservation"]["belief"])
    raise SystemExit(f"{CONFIG.name}'s {env_id!r} entry wraps no sb3_dfbt.BeliefObservation")


def fail_abandoned_trials(name: str) -> int:
    """Trials a killed worker left RUNNING can never finish: mark them failed (rl-zoo3 counts RUNNING ones)."""
    import optuna

    study = started_study(name)
    if study is None:
        return 0
    abandoned = [t for t in study.trials if t.state == optuna.trial.TrialState.RUNNING]
    for trial in abandoned:
        study._storage.set_trial_state_values(trial._trial_id, optuna.trial.TrialState.FAIL)
    return len(abandoned)


def prepare_study(name: str) -> None:
    """Create the study, record its command (relative paths: rl-zoo3 would record this machine's), and put the
    shipped config first (TPE then starts from a known point)."""
    import optuna

    study = optuna.create_study(storage=journal(name), study_name=name, direction="maximize", load_if_exists=True)
    spec, here = STUDIES[name], storage_of(name).relative_to(ROOT)
    zoo = spec.zoo_args(here, name, SCRATCH.relative_to(ROOT) / name / "logs", 0)
    zoo[zoo.index("--conf-file") + 1] = str(CONFIG.relative_to(ROOT))
    command = f"python benchmarks/tuning.py run {name}: python -m rl_zoo3.train {' '.join(zoo)}"
    recorded = study.user_attrs.get("command")
    if recorded != command:
        if recorded is not None:  # the study's settings changed part-way: keep which trials ran under which
            earlier = [
                *study.user_attrs.get("earlier_commands", []),
                {"trials": len(study.trials), "command": recorded},
            ]
            study.set_user_attr("earlier_commands", earlier)
        study.set_user_attr("command", command)
    if spec_params := STUDIES[name].shipped_params:
        if not study.trials:
            study.enqueue_trial(spec_params, user_attrs={"enqueued": "the shipped config"})


def worker_seeds(name: str, workers: int) -> list[int]:
    """Each worker's TPE seed: its own, so two workers never propose the same start-up trials, and new at every run.

    The seeds come from the committed journal's trial count, which only grows: seeded from anything a fresh
    machine lacks (the git-ignored worker logs), a resumed study's sampler restarted from its first seed and
    proposed its earlier start-up trials again. rl-zoo3 also seeds the trials' envs with it, so the seeds start at
    ``WORKER_SEEDS``, away from those ``check`` trains on.
    """
    first = WORKER_SEEDS + 100 * len(load_study(name).trials)
    return [first + worker for worker in range(workers)]


def _die_with_parent() -> None:
    # Linux: a worker gets SIGTERM when this process dies, so a killed study leaves no orphan training on.
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, signal.SIGTERM, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG


def finished(name: str) -> tuple[int, int, float | None]:
    """(complete, pruned, best value) of the study so far."""
    import optuna

    study = started_study(name)
    trials = [] if study is None else study.trials
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    pruned = sum(t.state == optuna.trial.TrialState.PRUNED for t in trials)
    return len(complete), pruned, max((t.value for t in complete), default=None)


def run(name: str, workers: int) -> None:
    study = STUDIES[name]
    folder, scratch = FOLDER / name, SCRATCH / name
    with exclusive_lock(folder, "study"):
        if abandoned := fail_abandoned_trials(name):
            print(f"{name}: {abandoned} trial(s) left running by a killed worker marked failed", flush=True)
        storage_of(name).parent.mkdir(parents=True, exist_ok=True)
        prepare_study(name)
        belief = scratch / belief_name(study.env_id)
        belief.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROOT / study.belief, belief)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        procs = []
        for worker, seed in enumerate(worker_seeds(name, workers)):
            log = (scratch / f"worker-{worker}-seed{seed}.log").open("w")
            zoo = study.zoo_args(storage_of(name), name, scratch / "logs", seed)
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "rl_zoo3.train", *zoo],
                    cwd=scratch,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    preexec_fn=_die_with_parent,
                )
            )
        print(f"{name}: {workers} worker(s) on {study.env_id}, {study.trials} trials of {study.steps} steps")
        start = time.time()
        while any(p.poll() is None for p in procs):
            time.sleep(30)
            complete, pruned, best = finished(name)
            best_text = "–" if best is None else f"{best:.1f}"
            print(
                f"{name}: {complete + pruned}/{study.trials} trials ({pruned} pruned), best {best_text}, "
                f"{(time.time() - start) / 60:.0f} min",
                flush=True,
            )
        failed = [p.returncode for p in procs if p.returncode]
        if failed:
            raise SystemExit(f"{name}: worker(s) exited with {failed}: see {scratch}/worker-*.log")


def tuned_kwargs(params: dict[str, Any]) -> dict[str, Any]:
    """A trial's raw parameters as DFBTSAC arguments, exactly as rl-zoo3 built them for the trial."""
    from sb3_dfbt.zoo.samplers import convert_dfbt_sac_params

    return convert_dfbt_sac_params(params)


def shipped_kwargs(env_id: str) -> dict[str, Any]:
    return {k: v for k, v in yml_entry(env_id).items() if k not in NOT_ALGO_KWARGS}


def trial_rows(study) -> list[dict[str, Any]]:
    import optuna

    rows = []
    for t in study.trials:
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED):
            continue
        # A pruned trial's value is its last evaluation (Optuna stores none for it).
        last = t.intermediate_values[max(t.intermediate_values)] if t.intermediate_values else None
        value = t.value if t.state == optuna.trial.TrialState.COMPLETE else last
        # Wall-clock minutes: what the config costs to train (one thread; this machine ran one other job beside it).
        minutes = t.duration.total_seconds() / 60 if t.duration is not None else None
        rows.append({"trial": t.number, "state": t.state.name.lower(), "value": value, "minutes": minutes, **t.params})
    return sorted(rows, key=lambda r: (r["state"] != "complete", -(r["value"] if r["value"] is not None else -np.inf)))


def yml_snippet(env_id: str, kwargs: dict[str, Any]) -> list[str]:
    entry = {env_id: {**{k: v for k, v in yml_entry(env_id).items() if k in NOT_ALGO_KWARGS}, **kwargs}}
    return ["```yaml", *yaml.safe_dump(entry, sort_keys=False).splitlines(), "```"]


def report(name: str) -> None:
    import optuna

    spec = STUDIES[name]
    study = load_study(name)
    rows = trial_rows(study)
    complete = [r for r in rows if r["state"] == "complete"]
    if len(complete) < 2:
        raise SystemExit(f"{name}: {len(complete)} complete trial(s); run the study first (see --help)")
    folder = FOLDER / name
    write_csv(folder / "trials.csv", rows)
    importance = optuna.importance.get_param_importances(
        study, evaluator=optuna.importance.PedAnovaImportanceEvaluator()
    )
    best = study.best_trial
    states = {s.name.lower(): sum(t.state == s for t in study.trials) for s in optuna.trial.TrialState}
    lines = header(
        f"DFBT-SAC study {name}: {spec.env_id}" + (f" ({spec.env_kwargs})" if spec.env_kwargs else ""),
        f"{len(study.trials)} trials ({', '.join(f'{n} {s}' for s, n in states.items() if n)}), "
        f"{spec.steps} env steps each, objective: mean return of {spec.eval_episodes} evaluation episodes at the "
        f"last of {spec.n_evaluations} evaluations (rl-zoo3's TrialEvalCallback); TPE, pruner {spec.pruner}; minutes: "
        "the trial's wall-clock time (one thread, beside one other job on this 2-core machine)",
        f"storage: study.log (Optuna journal); trials' command: {study.user_attrs.get('command', '?')}".replace(
            str(ROOT) + os.sep, ""
        ),
        *(
            f"trials 0–{e['trials'] - 1} ran under an earlier command: {e['command']}"
            for e in study.user_attrs.get("earlier_commands", [])
        ),
        command=script_command(__file__),
        machine=machine_description(versions=["torch", "optuna"]),
    )
    lines += ["## Best trials", ""]
    lines += markdown_table(complete[:10], float_format=".3g")
    lines += ["", f"## Best config (trial {best.number}, {best.value:.1f})", ""]
    lines += yml_snippet(spec.env_id, tuned_kwargs(best.params))
    lines += ["", "## Parameter importance (PED-ANOVA)", ""]
    lines += markdown_table([{"parameter": k, "importance": v} for k, v in importance.items()], float_format=".3f")
    write_markdown(folder / f"{name}.md", lines)
    save_figure(importance_figure(importance, name), folder / "importance.png")
    save_figure(n_steps_figure(rows, name), folder / "n_steps.png")
    print("\n".join(lines))


def importance_figure(importance: dict[str, float], title: str):
    fig = new_figure((7.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    names = list(importance)[::-1]
    ax.barh(names, [importance[n] for n in names], color="C0")
    ax.set_xlabel("importance (PED-ANOVA)")
    ax.set_title(title)
    fig.tight_layout()
    return fig


def n_steps_figure(rows: list[dict[str, Any]], title: str):
    """The objective against n_steps, one colour per target correction, open markers for pruned trials."""
    fig = new_figure((7.0, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    corrections = sorted({str(r.get("n_step_correction")) for r in rows})
    for i, correction in enumerate(corrections):
        for state, face in (("complete", f"C{i}"), ("pruned", "none")):
            pts = [r for r in rows if str(r.get("n_step_correction")) == correction and r["state"] == state]
            if not pts:
                continue
            ax.scatter(
                [r["n_steps"] for r in pts],
                [r["value"] for r in pts],
                facecolors=face,
                edgecolors=f"C{i}",
                marker="o",
                label=f"{correction}" + (" (pruned)" if state == "pruned" else ""),
            )
    ax.set_xlabel("n_steps (N)")
    ax.set_ylabel("objective: mean evaluation return")
    ax.set_title(f"{title}: n_steps slice, colour = n_step_correction")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _check_run(args: tuple[str, str, int, dict[str, Any], str, int | None]) -> None:
    name, label, seed, kwargs, out, trial = args
    import torch as th

    from sb3_dfbt.evaluation.methods import train_and_evaluate

    th.set_num_threads(1)
    spec = STUDIES[name]
    method = label if label in (REFERENCE, BELIEF_SAC) else "DFBT-SAC"
    result = train_and_evaluate(
        spec.base_env,
        method,
        spec.delay,
        seed,
        spec.check_steps or spec.steps,
        beliefs={"dfbt": str(ROOT / spec.belief)},
        arrival=spec.arrival,
        episodes=10,
        sac_kwargs={**spec.check_sac_kwargs, **kwargs} or None,
        eval_every=spec.check_eval_every,
        resume_dir=SCRATCH / name / "check-segments" / Path(out).stem,  # git-ignored; resumed after a kill
        segment=spec.check_eval_every,
    )
    result.update(label=label, sac_kwargs=kwargs, trial=trial)
    write_text_atomic(out, json.dumps(result, indent=1, default=float))
    print(f"{name}: {label} seed {seed}: {np.mean(result['returns']):.1f}", flush=True)


def check_configs(name: str, trial: int | None = None) -> dict[str, tuple[str, dict[str, Any], int | None]]:
    """File prefix -> (label, DFBTSAC kwargs, study trial) of what ``check`` trains: the study's best trial (or
    ``trial``), the config the study started from, SAC on the same belief and delay-free SAC.

    A trial's kwargs are what rl-zoo3 ran: the yml entry with the trial's parameters over it. "shipped" is the
    config the study started from (its enqueued trial 0), not today's yml entry.
    """
    spec, study = STUDIES[name], load_study(name)
    chosen = study.best_trial if trial is None else study.trials[trial]
    yml = shipped_kwargs(spec.env_id)
    return {
        "tuned": (f"tuned (trial {chosen.number})", {**yml, **tuned_kwargs(chosen.params)}, chosen.number),
        "shipped": (
            "shipped before the study",
            {**yml, **tuned_kwargs(spec.shipped_params)} if spec.shipped_params else yml,
            None,
        ),
        # issue #30's bar: DFBT-SAC at least as good as plain SAC acting on the same belief
        "SAC-on-DFBT-belief": (BELIEF_SAC, {}, None),
        "SAC": (REFERENCE, {}, None),
    }


def check_run_file(name: str, prefix: str, seed: int) -> Path:
    """Where ``check`` writes the finished run of config ``prefix`` on ``seed``, and its table reads it."""
    return FOLDER / name / "check" / f"{prefix}-seed{seed}.json"


def check(name: str, seeds: Sequence[int], jobs: int, trial: int | None = None, table_only: bool = False) -> None:
    """Train the missing check runs of ``seeds`` (``jobs`` at a time), then write the table. With ``table_only``,
    train nothing: the table covers those of ``seeds`` that every config has finished."""
    configs = check_configs(name, trial)
    folder = FOLDER / name / "check"
    folder.mkdir(parents=True, exist_ok=True)
    if table_only:
        done = [s for s in seeds if all(check_run_file(name, prefix, s).exists() for prefix in configs)]
        if not done:
            raise SystemExit(
                f"{name}: no seed of {list(seeds)} has a finished run for every config in {folder.name}/: run "
                "`check` without --table-only to train them"
            )
        seeds = done
    todo = []
    # seed by seed, so that a check stopped part-way leaves every config on the same seeds to compare
    for seed in seeds:
        for prefix, (label, kwargs, number) in configs.items():
            out = check_run_file(name, prefix, seed)
            if not out.exists():
                todo.append((name, label, seed, kwargs, str(out), number))
            elif (saved := json.loads(out.read_text()).get("trial")) is not None and saved != number:
                raise SystemExit(
                    f"{out.name} checked trial {saved}, not trial {number}: move the check/ folder aside to check "
                    f"trial {number}, or pass --trial {saved}"
                )
    if todo:
        print(f"{name}: {len(todo)} check run(s) to train, {jobs} at a time", flush=True)
        with ProcessPoolExecutor(jobs) as pool:
            list(pool.map(_check_run, todo))
    check_table(name, {prefix: (label, kwargs) for prefix, (label, kwargs, _) in configs.items()}, seeds)


def check_table(name: str, configs: dict[str, tuple[str, dict[str, Any]]], seeds: Sequence[int]) -> None:
    spec = STUDIES[name]
    folder = FOLDER / name / "check"
    by_label = {}
    for prefix, (label, _) in configs.items():
        runs = [json.loads(check_run_file(name, prefix, seed).read_text()) for seed in seeds]
        by_label[label] = runs  # each run keeps the kwargs it trained with (sac_kwargs)
    r_sac = float(np.mean([np.mean(r["returns"]) for r in by_label[REFERENCE]]))
    r_random = float(np.mean(random_returns(spec.base_env, 10)))
    rows = []
    for label, label_runs in by_label.items():
        if label == REFERENCE or not label_runs:
            continue
        scores = [normalized_return(float(np.mean(r["returns"])), r_random, r_sac) for r in label_runs]
        kw = label_runs[0]["sac_kwargs"]
        rows.append(
            {
                "config": label,
                "n_steps": kw.get("n_steps"),
                "n_step_correction": kw.get("n_step_correction"),
                "actor_input": kw.get("actor_input"),
                "normalised": f"{np.mean(scores):.2f} ± {np.std(scores):.2f}",
                "per seed": ", ".join(f"{s:.2f}" for s in scores),
                "mean return": float(np.mean([np.mean(r["returns"]) for r in label_runs])),
                "seeds": len(scores),
                "_scores": scores,
            }
        )
    shown = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    write_csv(folder.parent / "check.csv", shown)
    lines = header(
        f"Study {name}: the best config against the one shipped before the study, on unseen seeds",
        f"DFBT-SAC on {spec.base_env}, delay {spec.delay} ({spec.arrival}), {spec.check_steps or spec.steps} env "
        f"steps{f' (SAC settings under each: {spec.check_sac_kwargs})' if spec.check_sac_kwargs else ''}, seeds "
        f"{', '.join(map(str, seeds))} (rl-zoo3 seeds a trial's envs with its worker's seed: since 2026-12-23 those "
        f"start at {WORKER_SEEDS}); final score over 10 deterministic episodes; "
        f"R_random = {r_random:.1f} (uniform actions), R_sac = {r_sac:.1f} (delay-free SAC, same seeds and budget; "
        "its returns per seed: " + ", ".join(f"{np.mean(r['returns']):.1f}" for r in by_label[REFERENCE]) + ")",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(shown, formats={"mean return": ".1f"})
    write_markdown(folder.parent / "check.md", lines)
    fig = new_figure((6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for i, row in enumerate(rows):
        ax.bar(i, np.mean(row["_scores"]), color=f"C{i}", alpha=0.7)
        ax.scatter([i] * len(row["_scores"]), row["_scores"], color="black", s=12, zorder=3)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="delay-free SAC")
    ax.set_xticks(range(len(rows)), [r["config"] for r in rows], fontsize=8)
    ax.set_ylabel("normalised return")
    ax.set_title(f"{name}: unseen seeds")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, folder.parent / "check.png")
    print("\n".join(lines))


def rank_correlation(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's ρ: the correlation of the two samples' ranks (tied values share their mean rank).

    >>> rank_correlation([1, 2, 3, 4], [10, 20, 40, 30]), rank_correlation([1, 2, 3], [3, 2, 1])
    (0.8, -1.0)
    """

    def ranks(x: Sequence[float]) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        r = np.empty(len(x))
        r[x.argsort(kind="stable")] = np.arange(len(x))
        for value in np.unique(x):
            r[x == value] = r[x == value].mean()
        return r

    return round(float(np.corrcoef(ranks(a), ranks(b))[0, 1]), 12)


def matrix_cells(results: Path = MATRIX_RESULTS, env_id: str = "HalfCheetah-v5", seeds: int = 3) -> dict[str, dict]:
    """The paper matrix's finished cells of ``env_id`` (method @ setting) with all ``seeds``: the mean curve per
    evaluation step, and the final score (the mean over seeds of each run's final evaluation).

    The runs are the matrix's planned ones, read where the matrix saves them (:func:`matrix.plan.saved_results`).
    """
    planned = [r for r in planned_runs(PHASES) if r.env_id == env_id]
    runs: dict[str, list[dict[str, Any]]] = {}
    for run, result in saved_results(planned, Budget(results=results)).items():
        runs.setdefault(f"{run.method} @ {run.setting}", []).append(result)
    cells = {}
    for cell, cell_runs in runs.items():
        if len(cell_runs) < seeds:
            continue
        curves = [dict(map(tuple, r["curve"])) for r in cell_runs]
        common = sorted(set.intersection(*(set(c) for c in curves)))
        cells[cell] = {
            "curve": {step: float(np.mean([c[step] for c in curves])) for step in common},
            "final": float(np.mean([np.mean(r["returns"]) for r in cell_runs])),
        }
    return cells


def budget(name: str) -> None:
    """Why a study's reduced budget ranks like the matrix's 50k: Spearman's ρ, over the matrix's finished cells,
    between the mean score at each earlier evaluation and the final score at 50k (``budget.{md,csv,png}``)."""
    spec = STUDIES[name]
    cells = matrix_cells(MATRIX_RESULTS)
    if len(cells) < 4:
        folder = MATRIX_RESULTS.relative_to(ROOT)
        raise SystemExit(f"{folder} has {len(cells)} finished HalfCheetah-v5 cell(s): too few to rank")
    steps = sorted(set.intersection(*(set(c["curve"]) for c in cells.values())))
    dfbt = [k for k in cells if k.startswith("DFBT-SAC")]
    final_order = sorted(cells, key=lambda k: -cells[k]["final"])
    rows = []
    for step in steps:
        row = {"env steps": step, "ρ, all cells": rank_correlation(*_at(cells, list(cells), step))}
        row["ρ, DFBT-SAC cells"] = rank_correlation(*_at(cells, dfbt, step))
        best_early = max(cells, key=lambda k: cells[k]["curve"][step])
        row["best cell at this budget"] = best_early
        row["its rank at 50k"] = 1 + final_order.index(best_early)
        rows.append(row)
    folder = FOLDER / name
    folder.mkdir(parents=True, exist_ok=True)
    write_csv(folder / "budget.csv", rows)
    lines = header(
        f"Study {name}: {spec.steps} env steps per trial, and why that budget ranks like 50k",
        f"{len(cells)} finished cells of the paper matrix (HalfCheetah-v5, 50k steps, 3 seeds; {len(dfbt)} of them "
        "DFBT-SAC's): Spearman's ρ between each cell's mean evaluation return at a budget (its learning curve, 3 "
        "episodes per seed) and its final score at 50k (10 episodes per seed)",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(rows, float_format=".2f")
    write_markdown(folder / "budget.md", lines)
    save_figure(_budget_figure(cells, rows, spec.steps, name), folder / "budget.png")
    print("\n".join(lines))


def _at(cells: dict[str, dict[str, Any]], keys: list[str], step: int) -> tuple[list[float], list[float]]:
    return [cells[k]["curve"][step] for k in keys], [cells[k]["final"] for k in keys]


def _budget_figure(cells: dict[str, dict[str, Any]], rows: list[dict[str, Any]], steps: int, title: str):
    fig = new_figure((11.0, 4.0))
    left, right = fig.subplots(1, 2)
    for key in ("ρ, all cells", "ρ, DFBT-SAC cells"):
        left.plot([r["env steps"] for r in rows], [r[key] for r in rows], marker="o", label=key)
    left.axvline(steps, color="grey", linestyle="--", linewidth=1, label=f"the study's budget ({steps})")
    left.set(xlabel="env steps", ylabel="Spearman's ρ with the score at 50k", title=f"{title}: rank agreement")
    left.legend(fontsize=8)
    early, final = _at(
        cells, list(cells), max((r["env steps"] for r in rows if r["env steps"] <= steps), default=steps)
    )
    right.scatter(early, final, s=14)
    right.set(xlabel=f"mean return at {steps} steps", ylabel="final return at 50k", title="the matrix's cells")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    for action in ("run", "report", "check", "budget"):
        p = sub.add_parser(action)
        p.add_argument("study", choices=sorted(STUDIES))
        if action == "run":
            p.add_argument("--workers", type=int, default=2, help="rl-zoo3 processes sharing the study (one per core)")
        if action == "check":
            p.add_argument("--seeds", type=int, nargs="+", default=list(CHECK_SEEDS))
            p.add_argument("--jobs", type=int, default=2)
            p.add_argument("--trial", type=int, help="check this trial rather than the study's best")
            p.add_argument(
                "--table-only",
                action="store_true",
                help="train nothing: tabulate the seeds whose runs every config has finished",
            )
    args = parser.parse_args()
    if args.action == "run":
        run(args.study, args.workers)
    elif args.action == "report":
        report(args.study)
    elif args.action == "budget":
        budget(args.study)
    else:
        check(args.study, args.seeds, args.jobs, args.trial, args.table_only)


if __name__ == "__main__":
    main()
