"""The tables and plots, per env: every planned cell's runs and returns beside the paper's number, the
beliefs used, the verdict on each claim, and the learning curves."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
from delayed_control import belief_section, counted  # a sibling script: Python puts benchmarks/ on sys.path to run one

from matrix.beliefs import belief_horizon, checkpoint_records, checkpoint_used
from matrix.plan import CUT_SAC, EIGHT_STEP_SAC, HERE, MIXTURE_SAC, REFERENCE, SAC_KWARGS, SEEDS, VERSIONS, Budget, Run
from sb3_dfbt.evaluation import normalized_return, random_returns
from sb3_dfbt.report import (
    header,
    learning_curve_figure,
    machine_description,
    markdown_table,
    save_figure,
    slug,
    write_markdown,
)

PAPER = json.loads((HERE / "paper_numbers.json").read_text())
#: Our method -> the paper's column.
PAPER_COLUMN = {
    "A-SAC": "A-SAC",
    "BPQL": "BPQL",
    "ADRL": "ADRL",
    "SAC on recursive belief": "DATS",
    "SAC on GRU belief": "D-Dreamer",
    "SAC on AR belief": "D-SAC",
    "DFBT-SAC(1)": "DFBT-SAC(1)",
    "DFBT-SAC (forecast)": "DFBT-SAC",
}
TABLE_COLUMNS = (
    "delay",
    "method",
    "runs",
    "normalised (mean ± std)",
    "return (mean ± std)",
    "curve mean, normalised",
    "paper",
)


def paper_value(env_id: str, method: str, setting: str) -> str:
    if method == "DFBT-SAC (fine-tuned)":
        v = PAPER["fine_tune_delta32"].get(env_id, {}).get("offline + fine-tune") if setting == "32" else None
        return "–" if v is None else f"{v:.2f}"
    column = PAPER_COLUMN.get(method)
    if column is None:
        return "–"
    if setting.endswith("independent"):
        cell = PAPER["stochastic"].get(env_id, {}).get(setting.split()[0], {}).get(column)
    elif setting.endswith("ordered"):
        return "–"  # the paper has no ordered-arrival rows
    else:
        cell = PAPER["deterministic"].get(env_id, {}).get(setting, {}).get(column)
    if cell is None:
        return "–"
    return f"{cell[0]:.2f}" + ("" if cell[1] is None else f" ± {cell[1]:.2f}")


#: The agent claims this matrix tests in each setting, the paper's and one diagnostic of its N-step target:
#: (claim, method, compared with). ``None`` compares with the best rival of that setting: every other method
#: but those in ``NOT_RIVALS``.
AGENT_CLAIMS = (
    ("DFBT-SAC is the best method", "DFBT-SAC (forecast)", None),
    ("N-step targets beat 1-step ones (DFBT-SAC against DFBT-SAC(1))", "DFBT-SAC (forecast)", "DFBT-SAC(1)"),
    (
        "the delay-free critic beats SAC on the same belief (DFBT-SAC against SAC on the DFBT belief)",
        "DFBT-SAC (forecast)",
        "SAC on DFBT belief",
    ),
    (
        "a DFBT belief serves SAC better than the recursive one (SAC on the DFBT belief against SAC on the MLP belief)",
        "SAC on DFBT belief",
        "SAC on recursive belief",
    ),
    (
        "with no delay, 1-step targets beat 8-step ones (SAC against SAC with SB3's 8-step target, which sums "
        "behaviour rewards as DFBT-SAC's does)",
        REFERENCE,
        EIGHT_STEP_SAC,
    ),
    (
        "with no delay, the mixture correction wins the 8-step target's cost back (SAC with the mixture of the "
        "1..8-step targets against SAC with SB3's uncorrected 8-step target)",
        MIXTURE_SAC,
        EIGHT_STEP_SAC,
    ),
    (
        "with no delay, cutting each row at the first unlikely behaviour action wins the 8-step target's cost back "
        "(SAC with the cut 1..8-step targets against SAC with SB3's uncorrected 8-step target)",
        CUT_SAC,
        EIGHT_STEP_SAC,
    ),
)


#: DFBT-SAC with online belief fine-tuning is DFBT-SAC itself with one option on: the paper compares the two in a
#: table of their own (Table 4), so it is no rival in "DFBT-SAC is the best method".
NOT_RIVALS = frozenset({"DFBT-SAC (fine-tuned)"})


def verdict(ours: list[float], theirs: list[float]) -> str:
    """'holds' when ``ours`` is ahead by more than both spreads (one std each), 'does not hold' when behind
    by more, else 'within the seeds' spread'; one seed on either side gives no verdict, only the difference."""
    if not ours or not theirs:
        return "not measured yet"
    if min(len(ours), len(theirs)) < 2:
        return f"no verdict with one seed (difference {np.mean(ours) - np.mean(theirs):+.2f})"
    lo, hi = np.mean(ours) - np.std(ours), np.mean(ours) + np.std(ours)
    if lo > np.mean(theirs) + np.std(theirs):
        return "holds"
    if hi < np.mean(theirs) - np.std(theirs):
        return "does not hold"
    return "within the seeds' spread"


def claims_section(norms: dict[tuple[str, str], list[float]], checks: dict[Path, dict]) -> list[str]:
    """Each claim of the paper this matrix tests, with its verdict at this budget and the numbers behind it."""

    def show(setting: str, method: str) -> str:
        xs = norms.get((setting, method), [])
        return f"{method} {np.mean(xs):.2f} ({len(xs)} of {len(SEEDS)} seeds)" if xs else f"{method}: no run yet"

    lines = ["## What holds at this budget", ""]
    lines += [
        "Verdicts on normalised returns: 'holds' when the first mean is ahead by more than one std of each cell, "
        "'does not hold' when behind by as much, else within the spread; one seed gives no verdict.",
        "",
    ]
    for setting in dict.fromkeys(s for s, _ in norms):
        for claim, method, other in AGENT_CLAIMS:
            if other is None:
                rivals = [
                    (m, xs)
                    for (s, m), xs in norms.items()
                    if s == setting and m != method and m not in NOT_RIVALS and xs
                ]
                if not rivals:
                    continue
                other = max(rivals, key=lambda mx: np.mean(mx[1]))[0]
            if (setting, method) not in norms or (setting, other) not in norms:
                continue
            v = verdict(norms[(setting, method)], norms[(setting, other)])
            lines.append(f"- delay {setting}: {claim}: **{v}**. {show(setting, method)}; {show(setting, other)}.")
    for path, c in sorted(checks.items()):
        if c["kind"] != "dfbt":
            continue
        mlp = [d for q, d in checks.items() if d["kind"] == "recursive" and belief_horizon(q) == belief_horizon(path)]
        if not mlp:
            continue
        H = max(c["errors"])
        ours, theirs = c["errors"][H]["model"], mlp[0]["errors"][H]["model"]
        growth = {name: d["errors"][H]["model"] / d["errors"][1]["model"] for name, d in (("DFBT", c), ("MLP", mlp[0]))}
        lines.append(
            f"- belief at horizon {H} (`{path.name}`): DFBT's L1 is at most 0.5× the recursive MLP's: "
            f"**{'holds' if ours <= 0.5 * theirs else 'does not hold'}** ({ours:.3f} against {theirs:.3f}, "
            f"{ours / theirs:.2f}×)."
        )
        compounds = growth["MLP"] > growth["DFBT"]
        lines.append(
            f"- belief at horizon {H}: the recursive error compounds, growing faster with the horizon than DFBT's: "
            f"**{'holds' if compounds else 'does not hold'}** (L1@{H} / L1@1 is {growth['MLP']:.1f} for the MLP, "
            f"{growth['DFBT']:.1f} for DFBT; the GRU and AR beliefs are compared in `belief_accuracy`)."
        )
    return lines + [""]


#: Issue #30's targets for the best DFBT-SAC variant, per setting (HalfCheetah-v5, 50k steps), and for the
#: corrected 8-step target with no delay (against 1-step SAC, the normalisation's reference).
TARGETS = {"32": 0.70, "128": 0.55, "U(1,32) independent": 0.80}
NO_DELAY_TARGET = 0.90


def is_dfbt_sac(method: str) -> bool:
    """DFBT-SAC and its variants (the N, the target's correction, the actor's input, fine-tuning)."""
    return method.startswith("DFBT-SAC")


def targets_section(norms: dict[tuple[str, str], list[float]]) -> list[str]:
    """Issue #30's targets: the best DFBT-SAC variant of each setting against its target and against the best
    method that is not DFBT-SAC (ahead by more than one std of each), and the corrected 8-step target with no
    delay against ``NO_DELAY_TARGET``. A mean from fewer than all seeds says so; one seed gives no verdict."""

    def cell(xs: list[float]) -> str:
        return f"{np.mean(xs):.2f} ± {np.std(xs):.2f} ({len(xs)} of {len(SEEDS)} seeds)"

    def against(mean: float, target: float, seeds: int) -> str:
        if seeds < 2:
            return "no verdict with one seed"
        return ("met" if mean >= target else "missed") + ("" if seeds == len(SEEDS) else " so far")

    lines = [
        "## Issue #30's targets",
        "",
        "The best DFBT-SAC variant of each setting (by mean), against its target and against the best method that "
        "is not a DFBT-SAC variant ('ahead' needs more than one std of each cell, as for the claims).",
        "",
    ]
    for corrected in (MIXTURE_SAC, CUT_SAC):
        xs = norms.get(("none", corrected), [])
        if xs:
            verdict_ = against(float(np.mean(xs)), NO_DELAY_TARGET, len(xs))
            lines.append(f"- no delay, {corrected} ≥ {NO_DELAY_TARGET:.2f} of 1-step SAC: **{verdict_}**, {cell(xs)}.")
    for setting, target in TARGETS.items():
        ours = {m: xs for (s, m), xs in norms.items() if s == setting and is_dfbt_sac(m) and xs}
        if not ours:
            lines.append(f"- delay {setting}: no DFBT-SAC run yet (target {target:.2f}).")
            continue
        best = max(ours, key=lambda m: np.mean(ours[m]))
        rivals = {m: xs for (s, m), xs in norms.items() if s == setting and not is_dfbt_sac(m) and xs}
        line = (
            f"- delay {setting}: {best} {cell(ours[best])} against the target {target:.2f}: "
            f"**{against(float(np.mean(ours[best])), target, len(ours[best]))}**"
        )
        if rivals:
            rival = max(rivals, key=lambda m: np.mean(rivals[m]))
            ahead = verdict(ours[best], rivals[rival])
            line += f"; ahead of every other method (the best is {rival}, {cell(rivals[rival])}): **{ahead}**"
        lines.append(line + ".")
    return lines + [""]


def checkpoint_label(c: dict, runs: int) -> str:
    sha = f"SHA-256 {c['sha256'][:12]}" if c.get("sha256") else "SHA-256 not recorded"
    if c.get("same_belief_sha256"):  # runs may cite the bytes from before a metadata-only rewrite
        former = ", ".join(s[:12] for s in c["same_belief_sha256"])
        sha += f"; the same belief as {former}, whose metadata held an absolute dataset folder"
    return f"`{Path(c['path']).name}` ({sha}; {counted(runs, 'run')})"


def belief_lines(done: dict[Run, dict], checks: dict[Path, dict]) -> tuple[list[str], dict[Path, dict]]:
    """The tables' belief sections, and for each checkpoint name the check the claims use (most runs).

    Each name's checked checkpoint is shown, and each one it replaced that some runs used, in sections of their
    own (a lost checkpoint came from other data: its no-change guess differs too), each with how many runs used
    it. A bold line names the runs that no record covers and each cell whose seeds used different checkpoints.
    """
    # A checkpoint is keyed by its name and its place among the name's records: 0 the checked one, then `earlier`.
    used: Counter[tuple[Path, int]] = Counter()  # runs per checkpoint
    warnings = []
    by_cell: dict[tuple[str, str, Path], set[int]] = {}  # per cell and name: a run may use several beliefs
    for path, check in sorted(checks.items()):
        candidates = checkpoint_records(check)
        for r, res in done.items():
            for kind, name in res.get("beliefs", {}).items():
                if Path(name).name != path.name:
                    continue
                c = checkpoint_used(res, kind, check)
                if c is None:
                    warnings.append(f"**{r.setting} {r.method} s{r.seed} used a `{path.name}` no check record has**")
                    continue
                place = candidates.index(c)
                used[path, place] += 1
                by_cell.setdefault((r.setting, r.method, path), set()).add(place)
    warnings += [
        f"**{setting} {method}: its seeds used different checkpoints of one name** (see the runs counts above)"
        for (setting, method, _), places in by_cell.items()
        if len(places) > 1
    ]
    groups: dict[tuple[int, str], dict[str, dict]] = {}
    chosen = {}
    for path, check in sorted(checks.items()):
        candidates = checkpoint_records(check)
        chosen[path] = candidates[max(range(len(candidates)), key=lambda i: used[path, i])]  # ties: the checked one
        for i, c in enumerate(candidates):
            if i == 0 or used[path, i]:
                group = groups.setdefault((belief_horizon(path), c.get("lost", "")), {})
                group[f"{path.name} {i}"] = {**c, "kind": check["kind"], "label": checkpoint_label(c, used[path, i])}
    lines = []
    for (horizon, lost), group in sorted(groups.items()):
        if lost:
            lines += [f"Earlier checkpoints of these names, since lost ({lost}):", ""]
        lines += belief_section(group, horizon) + [""]
    if warnings:
        lines += [*warnings, ""]
    return lines, {p: {**c, "kind": checks[p]["kind"]} for p, c in chosen.items()}


def curve_mean(curve: list[list[float]], after: int) -> float | None:
    """Mean return of a learning curve's evaluations after ``after`` env steps (None where it has none).

    Those at or before ``learning_starts`` score a policy that has not been trained yet. While the agents are
    still learning, this mean is a steadier reading than the final score, where one seed's last episodes can
    move a cell by more than the gap between methods. A quick look shorter than ``learning_starts`` has no
    such evaluation.

    >>> curve_mean([[5000, 20.0], [10000, 100.0], [15000, 300.0]], after=5000)
    200.0
    """
    points = [ret for step, ret in curve if step > after]
    return float(np.mean(points)) if points else None


def normalised_curve_cell(curves: list[list[list[float]]], r_random: float, r_sac: float | None) -> str | None:
    """A cell's ``curve_mean`` per seed, normalised, as mean ± std.

    None before any run or reference, and where a run has no evaluation after ``learning_starts``.
    """
    means = [curve_mean(c, SAC_KWARGS["learning_starts"]) for c in curves]
    if not means or r_sac is None or None in means:
        return None
    scores = [normalized_return(m, r_random, r_sac) for m in means]
    return f"{np.mean(scores):.2f} ± {np.std(scores):.2f}"


def build_tables(
    planned: list[Run], budget: Budget, results: dict[Run, dict], checks: dict[Path, dict], command: str
) -> None:
    """Per env: the table of every planned cell (Markdown), its claims, and the learning curves (a plot)."""
    for env_id in dict.fromkeys(r.env_id for r in planned):
        env_table(env_id, [r for r in planned if r.env_id == env_id], budget, results, checks, command)


def env_table(
    env_id: str, mine: list[Run], budget: Budget, results: dict[Run, dict], checks: dict[Path, dict], command: str
) -> None:
    """One env's table, claims and learning curves, from the saved ``results`` of its planned runs ``mine``."""
    done = {r: results[r] for r in mine if r in results}
    reference_runs = [r for r in mine if r.method == REFERENCE and r in done]
    sac = [np.mean(done[r]["returns"]) for r in reference_runs]
    r_random = float(np.mean(random_returns(env_id, budget.episodes)))
    r_sac = float(np.mean(sac)) if sac else None
    settings = list(dict.fromkeys(r.setting for r in mine if r.method != REFERENCE))
    methods = list(dict.fromkeys(r.method for r in mine if r.method != REFERENCE))
    lines = matrix_header(env_id, mine, budget, done, sac, r_random, r_sac, command)
    beliefs, env_checks = belief_lines(done, {p: c for p, c in checks.items() if slug(env_id) in str(p)})
    lines += beliefs
    rows, norms = matrix_rows(env_id, mine, done, settings, methods, r_random, r_sac)
    if sac:
        assert r_sac is not None
        norms[("none", REFERENCE)] = [normalized_return(x, r_random, r_sac) for x in sac]  # for the claims
        rows.append(
            {
                "delay": "none",
                "method": REFERENCE,
                "runs": f"{len(sac)}/{len(SEEDS)}",
                "normalised (mean ± std)": "1.00",
                "return (mean ± std)": f"{np.mean(sac):.1f} ± {np.std(sac):.1f}",
                "curve mean, normalised": normalised_curve_cell(
                    [done[r]["curve"] for r in reference_runs], r_random, r_sac
                ),
                "paper": "1.00",
            }
        )
    lines += markdown_table(rows, list(TABLE_COLUMNS), align="llrlrll") + [""]
    lines += claims_section(norms, env_checks)
    if env_id == "HalfCheetah-v5":
        lines += targets_section(norms)
    stem = budget.results / f"{slug(env_id)}"
    write_markdown(stem.with_suffix(".md"), lines)
    if settings:  # one panel per delay; the delay-free reference is drawn in each
        save_figure(matrix_figure(env_id, mine, done, settings, methods), stem.with_suffix(".png"))
    print("\n".join(lines))


def matrix_header(
    env_id: str,
    mine: list[Run],
    budget: Budget,
    done: dict[Run, dict],
    sac: list,
    r_random: float,
    r_sac: float | None,
    command: str,
) -> list[str]:
    """The table's header: the protocol, the references, how many runs are done and where they trained."""
    lines = header(
        f"Paper-protocol matrix: {env_id}",
        f"{budget.steps} env steps per run, seeds {list(SEEDS)}, the same SB3 SAC settings for every method "
        f"(SB3 defaults with learning_starts={SAC_KWARGS['learning_starts']}); final score: {budget.episodes} "
        f"deterministic episodes on seeds 10000+; learning curves every {budget.eval_every} steps (3 episodes, "
        "other seeds)",
        "U(1,K) independent: a fresh d_t each step (the paper's protocol); U(1,K) ordered: each state its own "
        "latency (a different task, with rows of its own)",
        f"normalised = (R − R_random) / (R_sac − R_random); R_random = {r_random:.1f} (uniform actions), R_sac = "
        + (
            f"{r_sac:.1f} (delay-free SAC, {len(sac)} of {len(SEEDS)} seeds, same budget)"
            if sac
            else "not run yet (raw returns only)"
        ),
        f"runs: {len(done)} of {len(mine)} planned; a cell shows how many of its {len(SEEDS)} seeds are done",
        "runs trained on: "
        + "; ".join(
            f"{m} ({counted(n, 'run')})"
            for m, n in Counter(res.get("machine", "not recorded") for res in done.values()).items()
        ),
        f"curve mean: the normalised mean over each run's learning curve after step "
        f"{SAC_KWARGS['learning_starts']} (learning_starts), mean ± std over the seeds",
        "paper: the DFBT paper's normalised return for the same cell (1M steps, 5 seeds, D4RL data): a ceiling "
        "for this budget",
        command=command,
        machine=f"{machine_description(versions=VERSIONS)}; one torch thread per run",
    )
    return lines


def matrix_rows(
    env_id: str,
    mine: list[Run],
    done: dict[Run, dict],
    settings: list[str],
    methods: list[str],
    r_random: float,
    r_sac: float | None,
) -> tuple[list[dict], dict[tuple[str, str], list[float]]]:
    """One row per (setting, method) cell, and each cell's normalised scores (for the claims)."""
    rows, norms = [], {}
    for setting in settings:
        for method in methods:
            cell = [r for r in mine if r.setting == setting and r.method == method]
            if not cell:
                continue
            rets = [float(np.mean(done[r]["returns"])) for r in cell if r in done]
            norm = [normalized_return(x, r_random, r_sac) for x in rets] if r_sac is not None else []
            norms[(setting, method)] = norm
            curves = [done[r]["curve"] for r in cell if r in done]
            rows.append(
                {
                    "delay": setting,
                    "method": method,
                    "runs": f"{len(rets)}/{len(cell)}",
                    "normalised (mean ± std)": f"{np.mean(norm):.2f} ± {np.std(norm):.2f}" if norm else None,
                    "return (mean ± std)": f"{np.mean(rets):.1f} ± {np.std(rets):.1f}" if rets else None,
                    "curve mean, normalised": normalised_curve_cell(curves, r_random, r_sac),
                    "paper": paper_value(env_id, method, setting),
                }
            )
    return rows, norms


def matrix_figure(env_id: str, mine: list[Run], done: dict[Run, dict], settings: list[str], methods: list[str]):
    """The learning curves: one panel per delay setting, with the delay-free reference in each."""
    fig = learning_curve_figure(
        {
            f"{env_id}, delay {setting}": {
                method: [
                    done[r]["curve"]
                    for r in mine
                    if r in done and r.method == method and (r.setting == setting or method == REFERENCE)
                ]
                for method in methods + [REFERENCE]
            }
            for setting in settings
        },
        reference=REFERENCE,
        counts=True,
        ylabel="return (3 eval episodes)",
    )
    return fig
