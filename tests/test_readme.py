"""Every code block of the README is exercised: run as written, or checked where it cannot run here.

Each block has a kind (``readme_blocks.kind``); ``HOW`` says what this suite does with each:

- ``python`` (the Quickstart): run as written, in a temporary folder, with ``OMP_NUM_THREADS=1``.
- ``cli`` (the ``sb3-dfbt`` commands): run as written, each with a tiny budget appended (``CLI_TINY``).
- ``zoo-config`` (the bring-your-own-env yml): written to the file its first line names, then the command
  named there is run, with a tiny budget appended.
- ``zoo`` (the rl-zoo3 commands): run by test_zoo.py (train, enjoy, optimize, tiny budgets appended);
  checked here to be exactly those three.
- ``install`` (pip, ``make dist``): checked, not run (no network here): the torch pin make uses, the
  extras pyproject.toml has, the wheel name ``make dist`` writes, Makefile targets.
- ``make`` (the development commands): checked, not run (``make test`` would run this suite): each
  target is in the Makefile.
- ``diagram`` (the pipeline picture): not code.

A block of any other kind fails ``test_every_block_is_run_or_checked``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import gymnasium as gym
import pytest
import yaml
from readme_blocks import README, ROOT, Block, blocks, kind, of_kind, zoo_commands

HOW = {
    "python": "run",
    "cli": "run",
    "zoo-config": "run",
    "zoo": "run by test_zoo.py",
    "install": "checked",
    "make": "checked",
    "diagram": "not code",
}
#: Appended to each ``sb3-dfbt`` subcommand of the README (argparse takes the last value of an option).
CLI_TINY = {
    "collect": ["--random-steps", "300", "--sac-steps", "300", "--policy-steps", "200", "--no-progress"],
    "pretrain": ["--updates", "20"],
    "eval-belief": ["--windows", "64"],
    "evaluate": ["--episodes", "1"],
    "demo": ["--quick", "--no-progress"],
}
ZOO_TINY = ["-n", "300", "--hyperparams", "learning_starts:100", "--eval-freq", "-1", "--seed", "0"]
PYTORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
MAKEFILE = (ROOT / "Makefile").read_text()
# The docs pages the README links to (written beside it, at these fixed paths).
DOCS_PAGES = {
    "docs/index.md",
    "docs/delays.md",
    "docs/beliefs.md",
    "docs/algorithms.md",
    "docs/zoo.md",
    "docs/benchmarks.md",
    "docs/reliability.md",
    "docs/architecture.md",
    "docs/changelog.md",
    "docs/api.md",
    "docs/bring_your_own_env.md",
}


def block_id(block: Block) -> str:
    return f"line{block.line}"


def run_env(tmp_path: Path) -> dict[str, str]:
    """A user's shell, in a scratch folder: one torch thread, no display, datasets kept in the folder."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
        "PYTHONPATH": path,
        "MINARI_DATASETS_PATH": str(tmp_path / "datasets"),
    }


def run(args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(args, cwd=cwd, env=run_env(cwd), capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


# --- every block has a kind, and the kinds are the ones this file knows -----------------------


def test_every_block_is_run_or_checked():
    found = blocks()
    unknown = [str(b) for b in found if kind(b) not in HOW]
    assert not unknown, f"README blocks no test runs or checks (add them to readme_blocks.kind and HOW): {unknown}"
    assert {kind(b) for b in found} == set(HOW), "a kind of block this file expects is gone from the README"


def test_the_quickstart_is_short_and_the_readme_fits_its_budget():
    quickstart = of_kind("python")[0]  # the first Python block; the realistic-delays example follows it
    assert "DFBTSAC" in quickstart.text and len(quickstart.text.splitlines()) <= 25
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 250


def test_the_zoo_block_is_what_test_zoo_runs():
    assert sorted(zoo_commands()) == ["enjoy", "optimize", "train"]


# --- run ------------------------------------------------------------------------------------


@pytest.mark.parametrize("block", of_kind("python"), ids=block_id)
def test_python_block_runs_as_written(block, tmp_path):
    script = tmp_path / "readme_block.py"
    script.write_text(block.text)
    run([sys.executable, str(script)], tmp_path)


@pytest.mark.parametrize("block", of_kind("cli"), ids=block_id)
def test_cli_block_runs_with_a_tiny_budget(block, tmp_path):
    for command in block.commands():
        sub = command[1]
        assert sub in CLI_TINY, f"no tiny budget for `sb3-dfbt {sub}`: add one to CLI_TINY"
        run([sys.executable, "-m", "sb3_dfbt", *command[1:], *CLI_TINY[sub]], tmp_path)
        if "--out" in command and sub == "pretrain":
            assert (tmp_path / command[command.index("--out") + 1]).is_file()


@pytest.mark.parametrize("block", of_kind("zoo-config"), ids=block_id)
def test_zoo_config_block_trains_through_rl_zoo3(block, tmp_path):
    from sb3_dfbt.belief import DFBT
    from sb3_dfbt.belief.checkpoint import save_belief

    first = block.text.splitlines()[0]
    match = re.fullmatch(r"# (\S+), for: (python -m rl_zoo3\.train .*)", first)
    assert match, f"{block}: its first line must name the file and the command that reads it, not {first!r}"
    name, command = match[1], match[2].split()
    assert command[command.index("--conf-file") + 1] == name
    (tmp_path / name).write_text(block.text)
    [(env_id, config)] = yaml.safe_load(block.text).items()
    wrappers = [next(iter(w.items())) for w in config["env_wrapper"]]
    assert [w for w, _ in wrappers] == ["sb3_dfbt.DelayedObservation", "sb3_dfbt.BeliefObservation"]
    # The belief the file names: a tiny DFBT of the right size (the README's cli block makes a real one).
    env = gym.make(env_id)
    delay, belief = wrappers[0][1]["delay"], Path(wrappers[1][1]["belief"])
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    save_belief(DFBT(obs_dim, act_dim, horizon=delay, d_model=16, n_layers=1, n_heads=2), tmp_path / belief)
    run([sys.executable, *command[1:], *ZOO_TINY], tmp_path)
    algo = command[command.index("--algo") + 1]
    assert (tmp_path / "logs" / algo / f"{env_id}_1" / f"{env_id}.zip").is_file()


# --- check (install and development commands cannot run inside the test suite) ----------------


def make_targets() -> set[str]:
    return set(re.findall(r"^([\w-]+):", MAKEFILE, re.M))


def check_extras(spec: str, what: str) -> None:
    match = re.fullmatch(r"(.*?)\[([\w,-]+)\]", spec)
    assert match, f"{what}: {spec!r} names no extras"
    extras = set(match[2].split(","))
    assert extras <= set(PYPROJECT["optional-dependencies"]), f"{what}: unknown extras {extras}"


def check_pip_install(args: list[str]) -> None:
    """``pip install`` as the README writes it: torch as make pins it, the project from a clone, or its wheel."""
    if args[0].startswith("torch"):
        pin = re.search(r"^TORCH_CPU := (\S+)$", MAKEFILE, re.M)
        assert pin and args[0] == pin[1], f"torch {args[0]!r} is not the build make installs ({pin and pin[1]})"
        assert args[1:] in ([], ["--index-url", PYTORCH_CPU_INDEX]), f"torch from {args[1:]}: not the CPU build"
        return
    if args[0] == "-e":
        args = args[1:]
    assert len(args) == 1, f"pip install {args}: one requirement at a time"
    spec = args[0]
    if spec.startswith("dist/"):
        wheel = f"dist/{PYPROJECT['name'].replace('-', '_')}-{PYPROJECT['version']}-py3-none-any.whl"
        assert spec.startswith(wheel + "["), f"{spec!r} is not the wheel `make dist` writes ({wheel})"
    else:
        assert spec.startswith(".["), f"{spec!r}: install from the clone as .[extras]"
    check_extras(spec, "pip install")


@pytest.mark.parametrize("block", of_kind("install"), ids=block_id)
def test_install_block_uses_what_the_project_has(block):
    for command in block.commands():
        if command[0] == "make":
            assert command[1:] and set(command[1:]) <= make_targets(), f"{command}: not a Makefile target"
        else:
            check_pip_install(command[2:])
    text = README.read_text()
    for extra in re.findall(r"\| `\[(\w+)\]` \|", text):  # the extras table
        assert extra in PYPROJECT["optional-dependencies"], f"the README lists an extra pyproject lacks: {extra}"


@pytest.mark.parametrize("block", of_kind("make"), ids=block_id)
def test_make_block_names_makefile_targets(block):
    for command in block.commands():
        assert len(command) == 2 and command[1] in make_targets(), f"`{' '.join(command)}`: no such Makefile target"


# --- what the prose points at ---------------------------------------------------------------


def test_links_point_at_files_or_the_docs_pages():
    text = README.read_text()
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if re.match(r"https?://", target):
            continue
        if target.startswith("docs/"):
            assert target in DOCS_PAGES, f"README links to {target}, not one of the docs pages"
        else:
            assert (ROOT / target).exists(), f"README links to {target}, which is not in the repository"


def committed_halfcheetah() -> dict[tuple[str, str], tuple[str, str]]:
    """(delay, method) -> (normalised, paper) from the committed paper-matrix table."""
    rows = {}
    for line in (ROOT / "benchmarks/results/paper_matrix/halfcheetah-v5.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 7 and re.fullmatch(r"\d+/\d+", cells[2]):
            rows[cells[0], cells[1]] = (cells[3], cells[6])
    return rows


def test_the_halfcheetah_table_is_the_committed_one():
    committed = committed_halfcheetah()
    settings = {"Δ32": "32", "U(1,32)": "U(1,32) independent", "Δ128": "128"}
    methods = {"DFBT-SAC": "DFBT-SAC (forecast)"}
    lines = README.read_text().splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("| method | Δ32 |"))
    columns = [c.strip() for c in lines[header].strip("|").split("|")]
    checked = 0
    for line in lines[header + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        method = methods.get(cells[0], cells[0])
        for i in range(1, len(cells), 2):
            assert committed[settings[columns[i]], method] == (cells[i], cells[i + 1]), (method, columns[i])
            checked += 1
    assert checked >= 18
