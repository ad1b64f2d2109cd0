"""rl-zoo3 and Optuna: the start-up hook, delayed env ids, configs, samplers and the README's zoo commands."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import readme_blocks
import yaml

from sb3_dfbt import DelayedObservation
from sb3_dfbt.wrappers.registration import (
    BASE_ENVS,
    CONSTANT_DELAYS,
    RANGE_HIGHS,
    base_env_id,
    delayed_env_id,
    max_delay,
    register_delayed_envs,
)

ROOT = Path(__file__).resolve().parents[1]
HYPERPARAMS = ROOT / "hyperparams"


def python(code: str, env: dict | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=cwd, timeout=120)


def zoo(args: list[str], cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    """``python -m rl_zoo3.<args>``, as a user types it, in ``cwd``."""
    result = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=cwd, timeout=300)
    if check and result.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


# --- the start-up hook ------------------------------------------------------------------------


def test_interpreter_start_and_import_do_not_load_torch():
    out = python(
        "import sys; assert any(type(f).__name__ == 'ZooFinder' for f in sys.meta_path), sys.meta_path; "
        "assert 'sb3_dfbt' not in sys.modules; import sb3_dfbt; "
        "assert 'torch' not in sys.modules and 'rl_zoo3' not in sys.modules; print('ok')"
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_importing_rl_zoo3_registers_algorithms_samplers_and_envs():
    out = python(
        "from rl_zoo3.utils import ALGOS; "
        "from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER, HYPERPARAMS_CONVERTER; "
        "import gymnasium as gym; from sb3_dfbt import ADRL, DFBTSAC, BPQL; "
        "assert ALGOS['dfbt_sac'] is DFBTSAC and ALGOS['bpql'] is BPQL and ALGOS['adrl'] is ADRL; "
        "ours = {'dfbt_sac', 'bpql', 'adrl'}; "
        "assert ours <= set(HYPERPARAMS_SAMPLER) and ours <= set(HYPERPARAMS_CONVERTER); "
        "assert 'HalfCheetah-Delay32-v5' in gym.registry; print('ok')"
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_hook_can_be_switched_off():
    out = python("from rl_zoo3.utils import ALGOS; print('dfbt_sac' in ALGOS)", env={**os.environ, "SB3_DFBT_ZOO": "0"})
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_register_by_hand_where_the_hook_is_off():
    code = (
        "import sb3_dfbt.zoo; sb3_dfbt.zoo.register(); sb3_dfbt.zoo.register(); from rl_zoo3.utils import ALGOS; "
        "from rl_zoo3.exp_manager import ExperimentManager as M; "
        "print('dfbt_sac' in ALGOS, M.objective._sb3_dfbt, hasattr(M.__init__.__wrapped__, '__wrapped__'))"
    )
    out = python(code, env={**os.environ, "SB3_DFBT_ZOO": "0"})
    assert out.returncode == 0 and out.stdout.split() == ["True", "True", "False"], out.stderr


def test_hook_is_harmless_where_rl_zoo3_is_absent(tmp_path):
    import _sb3_dfbt_zoo

    finder = _sb3_dfbt_zoo.ZooFinder()
    assert finder.find_spec("rl_zoo3.utils", [str(tmp_path)]) is None  # nothing there: the normal ImportError follows
    assert finder.find_spec("json") is None  # other modules are never touched


def test_a_failing_registration_warns_instead_of_breaking_rl_zoo3(tmp_path):
    # A fake rl_zoo3.utils without ALGOS: registration fails, the import itself must still work.
    pkg = tmp_path / "rl_zoo3"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "utils.py").write_text("VALUE = 1\n")
    out = python(
        "import warnings; warnings.simplefilter('always'); import rl_zoo3.utils as u; print(u.VALUE)", cwd=tmp_path
    )
    assert out.returncode == 0 and out.stdout.strip() == "1", out.stderr
    assert "sb3-dfbt could not register" in out.stderr


# --- delayed env ids --------------------------------------------------------------------------


def test_delayed_env_ids_build_the_delay_wrapper():
    ids = register_delayed_envs()
    assert len(ids) == len(set(ids)) == len(BASE_ENVS) * (len(CONSTANT_DELAYS) + len(RANGE_HIGHS))
    assert {"Pendulum-Delay16-v1", "Pendulum-DelayU1to16-v1", "HalfCheetah-DelayU1to32-v5"} <= set(ids)
    inner = gym.make("Pendulum-DelayU1to8-v1", arrival="independent")
    while not isinstance(inner, DelayedObservation):
        inner = inner.env
    assert (inner.delay_low, inner.delay_high, inner.arrival) == (1, 8, "independent")
    assert base_env_id(inner) == "Pendulum-v1" and base_env_id(gym.make("Hopper-v5")) == "Hopper-v5"
    assert max_delay("Pendulum-DelayU1to8-v1") == 8 and max_delay("Hopper-Delay128-v5") == 128
    assert max_delay("Pendulum-v1") is None and max_delay("NoSuchEnv-v0") is None
    flat = gym.make("Pendulum-Delay8-v1", flatten=True)
    assert flat.observation_space.shape == (3 + 8 * 1 + 8 + 8 + 1,)
    obs, _ = flat.reset(seed=0)
    assert flat.observation_space.contains(obs)


def test_delayed_env_id_needs_a_version():
    assert delayed_env_id("HalfCheetah-v5", (1, 32)) == "HalfCheetah-DelayU1to32-v5"
    with pytest.raises(ValueError, match="version suffix"):
        delayed_env_id("MyEnv", 8)


# --- provided hyperparameters -----------------------------------------------------------------


def load_config(algo: str) -> dict:
    return {k: v for k, v in yaml.safe_load((HYPERPARAMS / f"{algo}.yml").read_text()).items() if k in gym.registry}


@pytest.mark.parametrize("algo", ["dfbt_sac", "bpql", "adrl", "sac"])
def test_configs_cover_the_papers_settings(algo):
    config = load_config(algo)
    for base in BASE_ENVS:
        for delay in (8, 32, 128, (1, 8), (1, 32), (1, 128)):
            assert delayed_env_id(base, delay) in config, (algo, base, delay)
    for env_id, params in config.items():
        assert params["policy"] == "MlpPolicy"
        if algo in ("sac", "bpql", "adrl"):
            assert params["env_kwargs"] == {"flatten": True}
        if algo == "adrl":
            assert params["n_steps"] == 3
        if algo == "dfbt_sac":
            # the paper's N, except the demo's setting, which ships its study's winner, and its range, which
            # keeps the config that study started from: its own study's best tied it on unseen seeds
            measured = {
                "Pendulum-Delay16-v1": dict(n_steps=12, actor_input="acted", n_step_correction="mixture"),
                "Pendulum-DelayU1to16-v1": dict(n_steps=1, actor_input="acted"),
            }
            expected = measured.get(env_id, dict(n_steps=8))
            assert {k: params.get(k, "forecast" if k == "actor_input" else None) for k in expected} == expected
            (wrapper,) = params["env_wrapper"]
            belief = wrapper["sb3_dfbt.BeliefObservation"]["belief"]
            base = gym.spec(env_id).kwargs["base_id"]
            assert belief == f"beliefs/{base}-dfbt-h{max_delay(env_id)}.pt"


def test_missing_belief_checkpoint_prints_the_pretrain_commands(tmp_path):
    # No --conf-file: sb3-dfbt's own dfbt_sac.yml is the default for its algorithms.
    result = zoo(
        ["rl_zoo3.train", "--algo", "dfbt_sac", "--env", "Pendulum-Delay8-v1", "-n", "10"], tmp_path, check=False
    )
    assert result.returncode != 0
    assert f"Loading hyperparameters from: {HYPERPARAMS / 'dfbt_sac.yml'}" in result.stdout
    assert "sb3-dfbt collect --env Pendulum-v1 --kind mixed" in result.stderr
    pretrain = "sb3-dfbt pretrain --dataset sb3-dfbt/pendulum-mixed-v0 --model dfbt --horizon 8"
    assert f"{pretrain} --out beliefs/Pendulum-v1-dfbt-h8.pt" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "logs").exists()


# --- Optuna -----------------------------------------------------------------------------------


def test_dfbt_sac_sampler_keeps_n_steps_within_the_delay():
    import optuna

    from sb3_dfbt.zoo.samplers import MAX_N_STEPS_ATTR, convert_dfbt_sac_params, sample_dfbt_sac_params

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen, targets = set(), set()
    for _ in range(40):
        trial = study.ask()
        trial.set_user_attr(MAX_N_STEPS_ATTR, 4)
        params = sample_dfbt_sac_params(trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        seen.add(params["n_steps"])
        targets.add((params["n_step_correction"], params["actor_input"]))
        assert {"gamma", "batch_size", "learning_rate", "tau", "policy_kwargs", "policy_delay"} <= set(params)
        assert 0.1 * params["learning_rate"] <= params["actor_learning_rate"] <= params["learning_rate"]
        study.tell(trial, 0.0)
    assert seen == {1, 2, 3, 4}
    assert {c for c, _ in targets} == {None, "mixture", "retrace", "cut"} and {a for _, a in targets} == {
        "forecast",
        "acted",
    }
    converted = convert_dfbt_sac_params(study.trials[0].params)
    assert converted["n_steps"] == study.trials[0].params["n_steps"] and "one_minus_gamma" not in converted
    raw = study.trials[0].params
    assert converted["actor_learning_rate"] == pytest.approx(raw["learning_rate"] * raw["actor_lr_ratio"])
    assert converted["policy_delay"] == raw["policy_delay"] and "actor_lr_ratio" not in converted
    assert converted["n_step_correction"] == raw["n_step_correction"] and converted["actor_input"] == raw["actor_input"]


# --- the README's zoo commands, on a tiny budget ----------------------------------------------


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    """A working folder as the README's zoo commands expect: ``hyperparams/`` and the belief the Δ8 config names."""
    from sb3_dfbt.belief import DFBT
    from sb3_dfbt.belief.checkpoint import save_belief

    folder = tmp_path_factory.mktemp("zoo")
    (folder / "hyperparams").symlink_to(HYPERPARAMS, target_is_directory=True)
    save_belief(DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2), folder / "beliefs" / "Pendulum-v1-dfbt-h8.pt")
    return folder


TINY = ["-n", "300", "--hyperparams", "learning_starts:100", "--eval-freq", "-1", "--seed", "0"]
# The README's commands, run as written with these appended (argparse takes an option's last value).
README_ZOO = readme_blocks.zoo_commands()
TINY_ENJOY = ["-n", "250"]
TINY_OPTIMIZE = [
    "-n",
    "300",
    "--hyperparams",
    "learning_starts:100",
    "--n-trials",
    "1",
    "--n-jobs",
    "1",
    "--n-startup-trials",
    "1",
    "--n-evaluations",
    "1",
    "--eval-episodes",
    "1",
    "--pruner",
    "none",
    "--no-optim-plots",
]


def test_the_readme_zoo_commands_are_the_pendulum_delay8_ones():
    assert sorted(README_ZOO) == ["enjoy", "optimize", "train"]
    for command in README_ZOO.values():
        assert readme_blocks.option(command, "--algo") == "dfbt_sac"
        assert readme_blocks.option(command, "--env") == "Pendulum-Delay8-v1"  # the belief zoo_dir provides


def test_zoo_train_and_enjoy_dfbt_sac(zoo_dir):
    zoo([*README_ZOO["train"], *TINY], zoo_dir)
    run = zoo_dir / "logs" / "dfbt_sac" / "Pendulum-Delay8-v1_1"
    assert (run / "Pendulum-Delay8-v1.zip").is_file()
    assert (
        "sb3_dfbt.BeliefObservation" in (run / "Pendulum-Delay8-v1" / "config.yml").read_text()
    )  # what enjoy rebuilds

    from sb3_dfbt import DFBTSAC

    model = DFBTSAC.load(run / "Pendulum-Delay8-v1.zip")
    assert model.n_steps == 8 and model.num_timesteps == 300
    assert np.isfinite(model.replay_buffer.rewards[: model.replay_buffer.size()]).all()

    result = zoo([*README_ZOO["enjoy"], *TINY_ENJOY], zoo_dir)
    assert "Episode Reward" in result.stdout


@pytest.mark.parametrize("algo", ["bpql", "adrl", "sac"])
def test_zoo_train_baselines(zoo_dir, algo):
    zoo(
        [
            "rl_zoo3.train",
            "--algo",
            algo,
            "--env",
            "Pendulum-Delay8-v1",
            "--conf-file",
            str(HYPERPARAMS / f"{algo}.yml"),
            *TINY,
        ],
        zoo_dir,
    )
    assert (zoo_dir / "logs" / algo / "Pendulum-Delay8-v1_1" / "Pendulum-Delay8-v1.zip").is_file()
    result = zoo(
        ["rl_zoo3.enjoy", "--algo", algo, "--env", "Pendulum-Delay8-v1", "-f", "logs/", "--no-render", "-n", "250"],
        zoo_dir,
    )
    assert "Episode Reward" in result.stdout


def one_trial_optimize(
    storage: str, study: str, env: str = "Pendulum-Delay8-v1", conf: str = str(HYPERPARAMS / "dfbt_sac.yml")
) -> list[str]:
    """``rl_zoo3.train`` arguments for one tiny DFBT-SAC tuning trial on ``env`` (delayed Pendulum), in ``study``."""
    # TINY_OPTIMIZE's budget (its trailing --no-optim-plots is left to the caller), on a study of its own
    budget = [arg for arg in TINY_OPTIMIZE if arg != "--no-optim-plots"]
    return ["--algo", "dfbt_sac", "--env", env, "--conf-file", conf, *budget, "-optimize",
            "--storage", storage, "--study-name", study]  # fmt: skip


def test_zoo_optimize_shares_a_study_through_a_storage_file(zoo_dir):
    import optuna

    command = README_ZOO["optimize"]
    storage = zoo_dir / readme_blocks.option(command, "--storage")
    # Two processes, one trial each, one study: what several machines sharing the file do.
    zoo([*command, *TINY_OPTIMIZE], zoo_dir)
    zoo([*command, *TINY_OPTIMIZE], zoo_dir)
    study = optuna.load_study(
        study_name=readme_blocks.option(command, "--study-name"),
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2, [t.state for t in study.trials]
    assert all(1 <= t.params["n_steps"] <= 8 and t.user_attrs["sb3_dfbt_max_n_steps"] == 8 for t in done)


def test_bpql_explains_what_to_do_with_a_dict_vecenv():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt import BPQL

    with pytest.raises(ValueError, match="flatten: true"):
        BPQL("MlpPolicy", DummyVecEnv([lambda: DelayedObservation(gym.make("Pendulum-v1"), 4)]))


# --- bring your own env (docs/bring_your_own_env.md), on the page's own commands --------------

BYO_PAGE = ROOT / "docs" / "bring_your_own_env.md"
BYO_ENV = "InvertedDoublePendulum-v5"


def page_block(name: str) -> str:
    """The text of the code block ``:name: <name>`` of the bring-your-own-env page, its options left out."""
    for block in BYO_PAGE.read_text().split("```")[1::2]:
        head, _, body = block.partition("\n")
        options = [line for line in body.splitlines() if line.startswith(":")]
        if head.startswith("{code-block}") and f":name: {name}" in options:
            return body.split("\n\n", 1)[1] if options else body
    raise AssertionError(f"no code block named {name} in {BYO_PAGE}")


def page_commands(name: str) -> list[list[str]]:
    """The page's commands in block ``name``, as argument lists: ``sb3-dfbt`` and ``python`` are this interpreter's."""
    commands = []
    for line in page_block(name).strip().splitlines():
        args = shlex.split(line)
        program = {"sb3-dfbt": [sys.executable, "-m", "sb3_dfbt"], "python": [sys.executable]}[args[0]]
        commands.append(program + args[1:])
    return commands


def run_command(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """A command of the page, in ``cwd``, with its Minari datasets in ``cwd/datasets`` (not the user's home)."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(cwd / "datasets")}
    result = subprocess.run(args, capture_output=True, text=True, cwd=cwd, env=env, timeout=600)
    if result.returncode != 0:
        raise AssertionError(f"{shlex.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


@pytest.fixture(scope="module")
def byo_dir(tmp_path_factory):
    """A folder where the page's belief commands ran, with its ``my.yml``."""
    folder = tmp_path_factory.mktemp("byo")
    (folder / "my.yml").write_text(page_block("byo-yml"))
    for args in page_commands("byo-belief-commands"):
        run_command(args, folder)
    return folder


def test_the_pages_yml_wraps_the_plain_env_in_delay_then_belief():
    entry = yaml.safe_load(page_block("byo-yml"))[BYO_ENV]
    assert BYO_ENV in gym.registry and max_delay(BYO_ENV) is None  # no delayed id: the yml does the wrapping
    delay, belief = entry["env_wrapper"]
    assert delay == {"sb3_dfbt.DelayedObservation": {"delay": 16}}
    assert belief == {"sb3_dfbt.BeliefObservation": {"belief": f"beliefs/{BYO_ENV}-dfbt-h16.pt"}}
    (pretrain,) = [c for c in page_commands("byo-belief-commands") if c[3] == "pretrain"]
    assert pretrain[pretrain.index("--out") + 1] == belief["sb3_dfbt.BeliefObservation"]["belief"]
    assert pretrain[pretrain.index("--horizon") + 1] == "16"


@pytest.mark.parametrize(
    "delay, low, high",
    [("16", 16, 16), ("[1, 16]", 1, 16), ("{gamma: {mean: 8, shape: 2, max: 16}}", 0, 16)],
    ids=["int", "range", "process"],
)
def test_env_wrapper_kwargs_from_yml_build_the_delay_the_page_lists(tmp_path, delay, low, high):
    """What rl-zoo3 hands the wrappers is what yaml parses: an int, a list, a process's JSON form."""
    from rl_zoo3.utils import get_wrapper_class

    from sb3_dfbt import BeliefObservation
    from sb3_dfbt.belief import DFBT
    from sb3_dfbt.belief.checkpoint import save_belief

    save_belief(
        DFBT(9, 1, horizon=16, d_model=16, n_layers=1, n_heads=2), tmp_path / "beliefs" / f"{BYO_ENV}-dfbt-h16.pt"
    )
    text = page_block("byo-yml").replace("delay: 16", f"delay: {delay}")
    hyperparams = yaml.safe_load(text)[BYO_ENV]
    cwd = os.getcwd()
    os.chdir(tmp_path)  # the belief path is relative to where rl-zoo3 runs
    try:
        env = get_wrapper_class(hyperparams)(gym.make(BYO_ENV))
    finally:
        os.chdir(cwd)
    assert isinstance(env, BeliefObservation) and env.observation_space == gym.make(BYO_ENV).observation_space
    delayed = env.env
    assert isinstance(delayed, DelayedObservation)
    assert (delayed.delay_low, delayed.delay_high, delayed.horizon) == (low, high, 16)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(5):  # the pendulum may fall within 5 random steps: a new episode then
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    assert env.observation_space.contains(obs.astype(env.observation_space.dtype))


def test_bring_your_own_env_recipe_trains_and_enjoys(byo_dir):
    from sb3_dfbt import DFBTSAC
    from sb3_dfbt.belief import load_belief

    belief = load_belief(byo_dir / "beliefs" / f"{BYO_ENV}-dfbt-h16.pt")
    assert belief.horizon == 16 and belief.checkpoint_metadata["env_id"] == BYO_ENV
    train, enjoy = page_commands("byo-train-commands")
    run_command(train, byo_dir)
    run = byo_dir / "logs" / "dfbt_sac" / f"{BYO_ENV}_1"
    config = (run / BYO_ENV / "config.yml").read_text()
    assert "sb3_dfbt.DelayedObservation" in config and "sb3_dfbt.BeliefObservation" in config  # what enjoy rebuilds
    model = DFBTSAC.load(run / f"{BYO_ENV}.zip")
    assert model.n_steps == 8 and model.num_timesteps == 300
    assert model.observation_space == gym.make(BYO_ENV).observation_space  # the belief state, not the Dict
    assert "Episode Reward" in run_command(enjoy, byo_dir).stdout


def test_tuning_a_wrapped_base_id_keeps_n_steps_within_its_delay(byo_dir):
    """The delay is in env_wrapper, not in the env id: the sampler's range still stops at it (Δ4 here, not 16)."""
    import optuna

    conf = byo_dir / "my_delay4.yml"
    conf.write_text(page_block("byo-yml").replace("delay: 16", "delay: 4"))
    (tune,) = page_commands("byo-tuning-command")
    storage = byo_dir / "byo_study.log"
    # The page's command, cut to one tiny trial (the later arguments win).
    zoo([*tune[2:], *one_trial_optimize(str(storage), "byo", env=BYO_ENV, conf=str(conf)), "--no-optim-plots"], byo_dir)
    study = optuna.load_study(
        study_name="byo",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.COMPLETE
    assert trial.user_attrs["sb3_dfbt_max_n_steps"] == 4 and 1 <= trial.params["n_steps"] <= 4


def test_the_delay_for_n_steps_comes_from_the_env_as_built():
    from types import SimpleNamespace

    from rl_zoo3.utils import get_wrapper_class

    from sb3_dfbt.zoo import env_max_delay

    def manager(env_id, env_kwargs=None, wrappers=None):
        wrapper = get_wrapper_class({"env_wrapper": wrappers}) if wrappers else None
        return SimpleNamespace(
            env_name=SimpleNamespace(gym_id=env_id), env_kwargs=env_kwargs or {}, env_wrapper=wrapper
        )

    assert env_max_delay(manager("Pendulum-Delay8-v1")) == 8
    assert env_max_delay(manager("Pendulum-Delay8-v1", {"delay": [1, 5]})) == 5  # an env kwarg overrides the id
    assert env_max_delay(manager("Pendulum-v1", wrappers=[{"sb3_dfbt.DelayedObservation": {"delay": [2, 6]}}])) == 6
    wrapped = [{"sb3_dfbt.DelayedObservation": {"delay": 3, "horizon": 7}}]
    assert env_max_delay(manager("Pendulum-v1", wrappers=wrapped)) == 7  # the window H, as set
    assert env_max_delay(manager("Pendulum-v1")) is None


@pytest.mark.parametrize("case", ["missing belief", "bad delay", "verbose"])
def test_a_zoo_run_that_cannot_start_says_how_to_fix_it_and_leaves_no_folder(tmp_path, case):
    yml = page_block("byo-yml")
    if case != "missing belief":
        yml = yml.replace("delay: 16", "delay: -3")
    (tmp_path / "my.yml").write_text(yml)
    earlier = tmp_path / "logs" / "dfbt_sac" / f"{BYO_ENV}_1"
    if case == "bad delay":  # an earlier run's folder stays as it was
        earlier.mkdir(parents=True)
        (earlier / "kept.txt").write_text("an earlier run")
    (train, _) = page_commands("byo-train-commands")
    extra = ["--verbose", "2"] if case == "verbose" else []
    result = zoo([*train[2:], *extra], tmp_path, check=False)
    assert result.returncode == 1
    if case == "verbose":  # --verbose 2 keeps the traceback
        assert "Traceback" in result.stderr and "ValueError: delay=-3" in result.stderr
    else:
        assert "Traceback" not in result.stderr
        first, *rest = result.stderr.strip().splitlines()
        if case == "missing belief":
            assert first.startswith(f"rl_zoo3.train: error: no belief checkpoint at beliefs/{BYO_ENV}-dfbt-h16.pt")
            assert rest == [
                f"sb3-dfbt collect --env {BYO_ENV} --kind mixed",
                "sb3-dfbt pretrain --dataset sb3-dfbt/inverteddoublependulum-mixed-v0 --model dfbt --horizon 16 "
                f"--out beliefs/{BYO_ENV}-dfbt-h16.pt",
            ]
        else:
            assert first.startswith("rl_zoo3.train: error: delay=-3 is not a delay") and not rest
            assert "use an int in 1.." in first
    if case == "bad delay":
        assert sorted(p.name for p in (tmp_path / "logs" / "dfbt_sac").iterdir()) == [earlier.name]
        assert [p.name for p in earlier.iterdir()] == ["kept.txt"]
    else:
        assert not (tmp_path / "logs").exists()


# --- Optuna on a real PostgreSQL server (several machines share one study) ---------------------


def test_two_zoo_workers_share_one_study_on_postgresql(zoo_dir, postgres_url):
    """``-optimize --storage postgresql://...`` from two processes at once: every trial lands in one study."""
    import optuna

    base = [
        "-m",
        "rl_zoo3.train",
        *one_trial_optimize(postgres_url, "dfbt-pendulum-pg"),
        "--no-optim-plots",
    ]
    # As the README says: create the study once, then start the workers. Two processes that both
    # find an empty database race to create Optuna's tables, and one fails on PostgreSQL's catalog.
    subprocess.run(
        [
            str(Path(sys.executable).with_name("optuna")),
            "create-study",
            "--storage",
            postgres_url,
            "--study-name",
            "dfbt-pendulum-pg",
            "--direction",
            "maximize",
        ],
        check=True,
        capture_output=True,
    )
    # Each worker gets its own log folder: two zoo processes in one folder pick the same experiment id.
    workers = [
        subprocess.Popen(
            [sys.executable, *base, "--log-folder", f"logs-worker{i}", "--seed", str(i)],
            cwd=zoo_dir,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [w.communicate(timeout=600) for w in workers]
    for w, (out, err) in zip(workers, outputs, strict=True):
        assert w.returncode == 0, f"{out[-2000:]}\n{err[-3000:]}"
    study = optuna.load_study(study_name="dfbt-pendulum-pg", storage=postgres_url)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(study.trials) == len(done) == 2, [t.state for t in study.trials]
    assert all(1 <= t.params["n_steps"] <= 8 and t.user_attrs["sb3_dfbt_max_n_steps"] == 8 for t in done)


def _zoo_policy_kwargs(text: str) -> dict:
    """rl-zoo3 evaluates a yml ``policy_kwargs`` string; here only ``dict(key=<literal>, ...)`` is read, safely."""
    import ast

    call = ast.parse(text, mode="eval").body
    assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "dict" and not call.args
    return {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}


def test_the_demos_tuned_method_is_the_shipped_pendulum_d16_config():
    from sb3_dfbt.evaluation.methods import PENDULUM_D16_TUNED, method_spec

    entry = load_config("dfbt_sac")["Pendulum-Delay16-v1"]
    algo = {k: v for k, v in entry.items() if k not in ("n_timesteps", "policy", "env_wrapper")}
    algo["policy_kwargs"] = _zoo_policy_kwargs(algo["policy_kwargs"])
    assert dict(PENDULUM_D16_TUNED) == algo
    assert dict(method_spec("DFBT-SAC (tuned, Pendulum Δ16)").kwargs) == algo


def test_the_realistic_delays_recipe_trains_dfbt_sac_on_halfcheetah_from_the_command_line(tmp_path):
    """Gamma latencies, 5% loss and a one-step action delay, through rl-zoo3's env_wrapper list as the page has it."""
    from sb3_dfbt import DFBTSAC
    from sb3_dfbt.belief import DFBT
    from sb3_dfbt.belief.checkpoint import save_belief
    from sb3_dfbt.delays import Gamma

    entry = yaml.safe_load(page_block("byo-realistic-yml"))["HalfCheetah-v5"]
    (pretrain, train) = page_commands("byo-realistic-commands")
    belief = entry["env_wrapper"][1]["sb3_dfbt.BeliefObservation"]["belief"]
    assert pretrain[pretrain.index("--out") + 1] == belief and pretrain[pretrain.index("--horizon") + 1] == "33"
    assert pretrain[pretrain.index("--config") + 1] == "use_rewards=false"  # the κ rows' rewards are unknown
    # A tiny belief of the pretrain command's config stands in for the dataset's (minutes to collect).
    save_belief(DFBT(17, 6, horizon=33, d_model=16, n_layers=1, n_heads=2, use_rewards=False), tmp_path / belief)
    (tmp_path / "realistic.yml").write_text(page_block("byo-realistic-yml"))
    run_command([*train, "-n", "300", "--hyperparams", "learning_starts:100"], tmp_path)
    run = tmp_path / "logs" / "dfbt_sac" / "HalfCheetah-v5_1"
    model = DFBTSAC.load(run / "HalfCheetah-v5.zip", env=None)
    assert model.num_timesteps == 300 and model.n_transitions > 0
    config = (run / "HalfCheetah-v5" / "config.yml").read_text()
    assert "action_delay: 1" in config and "loss: 0.05" in config and "gamma" in config
    from rl_zoo3.utils import get_wrapper_class

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        env = get_wrapper_class(entry)(gym.make("HalfCheetah-v5"))
    finally:
        os.chdir(cwd)
    delayed = env.env
    assert isinstance(delayed, DelayedObservation) and delayed.window_length == 33
    assert delayed.delay_process == Gamma(mean=8, shape=2, max=32) and (delayed.loss, delayed.action_delay) == (0.05, 1)
