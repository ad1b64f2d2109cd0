"""The matrix's plan: its runs (``Run``) and their budget (``Budget``), the phases, which runs are done and
the CPU time of those pending, and the simulator the saved runs must have been made under."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
from delayed_control import delay_label, setting_label  # a sibling script: benchmarks/ is on sys.path

from sb3_dfbt.evaluation.methods import HALFCHEETAH_D32_CANDIDATES, study_candidate
from sb3_dfbt.report import slug

#: ``benchmarks/``, the scripts' folder (this package sits in it).
HERE = Path(__file__).resolve().parents[1]

RESULTS = HERE / "results" / "paper_matrix"
AGENTS = HERE / "runs" / "paper_matrix"  # trained agents (zip): large, kept out of git
STEPS, EVAL_EVERY, EPISODES, SEEDS = 50_000, 5_000, 10, (0, 1, 2)
SAC_KWARGS = {"learning_starts": 5_000}
#: The versions the committed results were made with (``make`` installs with them).
CONSTRAINTS = HERE.parent / "constraints.txt"
#: The packages whose versions each run and table records: the simulator's and the learners' numbers depend on them.
VERSIONS = ("torch", "mujoco", "gymnasium", "stable-baselines3")
PHASE1_METHODS = (
    "DFBT-SAC (forecast)",
    "DFBT-SAC(1)",
    "SAC on DFBT belief",
    "SAC on recursive belief",
    "BPQL",
    "ADRL",
    "A-SAC",
)
#: Issue #30's new DFBT-SAC variants (the corrected multi-step targets, the actor on what it acted on), on the
#: paper's protocol settings, beside phase 1's cells. Chosen from the Pendulum comparisons: the variants table
#: (benchmarks/dfbt_sac_variants.py) and the Δ16 study, whose ten best trials all had the acted inputs and a mixture
#: or retrace target. "DFBT-SAC (cut)" (the paper's actor inputs) came after the no-delay rows: there SAC with the
#: cut 8-step target came close to 1-step SAC on its first seed, the mixture did not. The DFBT checkpoints are
#: the regenerated ones, labelled in the table.
#: The HalfCheetah Δ32 study's candidates (benchmarks/tuning.py: the best trials at 25k) are checked here at the full
#: budget, the cheapest first.
PHASE3_METHODS = (
    "DFBT-SAC(1) (acted)",
    "DFBT-SAC (mixture, acted)",
    "DFBT-SAC (retrace, acted)",
    "DFBT-SAC (cut)",
    *map(study_candidate, HALFCHEETAH_D32_CANDIDATES),
)
REFERENCE = "SAC (no delay)"
#: DFBT-SAC's 8-step target alone (SB3 SAC with n_steps=8, no delay, no belief): does it cost the controller?
EIGHT_STEP_SAC = "SAC (no delay, 8-step)"
#: The same with the mixture correction (n' ~ U{1..8} per sampled row): does the correction win the cost back?
MIXTURE_SAC = "SAC (no delay, 8-step mixture)"
#: ... and each row cut before the first intermediate action the current policy finds unlikely (π/μ < 0.1).
CUT_SAC = "SAC (no delay, 8-step cut)"


@dataclass(frozen=True)
class Budget:
    """Where runs go and how long they are (the defaults are the matrix's; smaller ones are for a quick look)."""

    steps: int = STEPS
    eval_every: int = EVAL_EVERY
    episodes: int = EPISODES
    results: Path = RESULTS
    agents: Path = AGENTS


@dataclass(frozen=True)
class Run:
    env_id: str
    method: str
    delay: int | tuple[int, int] | None
    arrival: str
    seed: int

    @property
    def setting(self) -> str:
        return "none" if self.delay is None else setting_label(self.delay, self.arrival)

    def name(self, budget: Budget) -> str:
        return f"{slug(self.method)}_{slug(delay_label(self.delay))}_{self.arrival}_s{self.seed}_{budget.steps}steps"

    def result_path(self, budget: Budget) -> Path:
        return budget.results / slug(self.env_id) / "agents" / f"{self.name(budget)}.json"

    @property
    def horizon(self) -> int | None:
        return None if self.delay is None else self.delay if isinstance(self.delay, int) else self.delay[1]


PHASES = (1, 2, 3)


def phase_runs(phase: int) -> list[Run]:
    """The planned runs of a phase, in the order they are worth running."""
    runs: list[Run] = []

    def add(env_id, settings, methods):
        for seed in SEEDS:
            runs.append(Run(env_id, REFERENCE, None, "ordered", seed))  # R_sac first: every cell needs it
            for delay, arrival in settings:
                runs.extend(Run(env_id, m, delay, arrival, seed) for m in methods)

    if phase == 1:
        add("HalfCheetah-v5", [(32, "ordered"), ((1, 32), "independent"), (128, "ordered")], PHASE1_METHODS)
    elif phase == 2:
        runs.extend(Run("HalfCheetah-v5", EIGHT_STEP_SAC, None, "ordered", seed) for seed in SEEDS)  # cheap: first
        add("HalfCheetah-v5", [(32, "ordered")], ("SAC on GRU belief", "SAC on AR belief", "DFBT-SAC (fine-tuned)"))
        add("HalfCheetah-v5", [((1, 32), "ordered")], PHASE1_METHODS)
        add("Hopper-v5", [(32, "ordered"), ((1, 32), "independent")], PHASE1_METHODS)
    elif phase == 3:
        for method in (MIXTURE_SAC, CUT_SAC):  # no belief: first
            runs.extend(Run("HalfCheetah-v5", method, None, "ordered", seed) for seed in SEEDS)
        add("HalfCheetah-v5", [(32, "ordered"), (128, "ordered"), ((1, 32), "independent")], PHASE3_METHODS)
    else:
        raise SystemExit(f"--phase {phase}: the phases are {', '.join(map(str, PHASES))}")
    return list(dict.fromkeys(runs))  # the reference runs are shared between settings


def planned_runs(phases: Iterable[int]) -> list[Run]:
    """The runs of ``phases``, each once: the phases share a task's delay-free SAC runs."""
    return list(dict.fromkeys(r for p in phases for r in phase_runs(p)))


def pinned_versions(path: Path = CONSTRAINTS) -> dict[str, str]:
    """The ``name==version`` lines of a pip constraints file."""
    lines = (line.split("#")[0].strip() for line in path.read_text().splitlines())
    return dict(line.split("==", 1) for line in lines if "==" in line)


def check_simulator(installed: str | None = None, pins: Path = CONSTRAINTS) -> None:
    """Stop where the installed MuJoCo is not the one the matrix's runs were made with: another version
    simulates differently (HalfCheetah's random return moves by 1%), so a new run or R_random would not be
    comparable with the saved ones."""
    want = pinned_versions(pins).get("mujoco")
    have = installed or metadata.version("mujoco")
    if want is not None and have != want:
        raise SystemExit(
            f"mujoco {have} is installed, but the matrix's runs were made under mujoco {want} ({pins.name}), "
            f"which simulates differently: install that one with `pip install -c {pins.name} mujoco mujoco-core "
            "mujoco-studio` (or run `make`), then run again"
        )


def pending_estimate(pending: list[Run], done: dict[Run, dict]) -> str:
    """The pending runs' CPU time, from the finished runs of the same env and method (each ran on one core): a
    guide for planning. A run's CPU time where it recorded one, else its wall time, which also counts any pause
    of its worker; the median, so that a few paused runs do not carry it."""
    if not pending:
        return "nothing pending"
    costs: dict[tuple[str, str], list[float]] = {}
    for r, result in done.items():
        if result.get("resumed_from") is None and "finished_at" in result:  # a resumed run's time misses its start
            wall = result["finished_at"] - result["started_at"]
            costs.setdefault((r.env_id, r.method), []).append(result.get("cpu_seconds", wall))
    known = [r for r in pending if (r.env_id, r.method) in costs]
    unknown = len(pending) - len(known)
    if not known:
        return (
            f"no estimate: none of the {unknown} pending runs has a finished run of its env and method that ran "
            "from start to end (a resumed run's time misses its start)"
        )
    hours = sum(float(np.median(costs[(r.env_id, r.method)])) for r in known) / 3600
    return (
        f"about {hours:.1f} CPU-hours for {len(known)} pending runs (the median time of the finished runs of the "
        "same env and method, one core each: CPU time where recorded, else wall time)"
        + (
            f"; {unknown} more with no finished run of their env and method that ran from start to end yet"
            if unknown
            else ""
        )
    )


def saved_results(planned: list[Run], budget: Budget) -> dict[Run, dict]:
    return {r: json.loads(r.result_path(budget).read_text()) for r in planned if r.result_path(budget).is_file()}
