"""The ``sb3-dfbt`` command line: collect, pretrain, eval-belief, evaluate, demo."""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_dfbt.belief import PAPER_CONFIG, belief_class, prepare_pretraining, resume_path_for, run_pretraining
from sb3_dfbt.belief.base import MAX_DIM, check_config
from sb3_dfbt.belief.checkpoint import read_checkpoint
from sb3_dfbt.belief.evaluate import evaluate_checkpoints
from sb3_dfbt.common.loading import UnsafeAgentFileError, load_agent_file
from sb3_dfbt.data import (
    Episode,
    check_dataset_id,
    check_env,
    collect_mixed,
    collect_random,
    dataset_name,
    datasets_root,
    find_dataset,
    load_episodes,
    read_record,
    require_minari,
    write_minari_dataset,
)
from sb3_dfbt.demo import DemoBudget, run_demo
from sb3_dfbt.dfbt_sac import DFBTSAC
from sb3_dfbt.evaluation import evaluate_returns, load_references, normalized_return
from sb3_dfbt.evaluation.methods import method_env
from sb3_dfbt.extras import MissingExtraError
from sb3_dfbt.files import DiskFullError, InputError, LockHeldError, check_free_space, check_writable, exclusive_lock
from sb3_dfbt.wrappers.delay import Arrival, DelaySpec, parse_delay
from sb3_dfbt.zoo import ALGO_NAMES, ALGOS

#: What a command's own work may raise about the files and data the user named: printed as a usage error
#: (exit 2), without a traceback. Any other exception, a plain ValueError or TypeError included, is a bug
#: and keeps its traceback; arguments are interpreted (and refused) in the checks, or in `_arguments` blocks.
USER_ERRORS = (InputError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError)
#: What the machine may refuse while a command works (a full disk, an output another run holds, an optional
#: dependency the command needs that is not installed, with the pip command that installs it): one line, exit 1.
RUN_ERRORS = (DiskFullError, LockHeldError, MissingExtraError)


@contextmanager
def _arguments(parser: argparse.ArgumentParser) -> Iterator[None]:
    """The block only interprets arguments (reads or builds what they name): a ValueError/TypeError is a usage error."""
    try:
        yield
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))


def _number(kind: type, low: float, *, strict: bool = False, high: float | None = None, what: str = ""):
    """An argparse ``type``: ``kind`` (int or float) ``>= low`` (``> low`` if ``strict``) and ``< high``."""
    bound = f"> {low}" if strict else f">= {low}"
    bound += "" if high is None else f" and < {high}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an int' if kind is int else 'a number'}{what}"
            ) from None
        if not math.isfinite(value) or value < low or (strict and value == low) or (high is not None and value >= high):
            raise argparse.ArgumentTypeError(f"{text!r} must be {bound}{what}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


positive_int = _number(int, 1)
nonnegative_int = _number(int, 0)
positive_float = _number(float, 0.0, strict=True)
fraction = _number(float, 0.0, high=1.0)


def dataset_id_arg(text: str) -> str:

    try:
        return check_dataset_id(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _config_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_config(pairs: Sequence[str]) -> dict:
    config = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--config expects key=value pairs, got {pair!r}")
        config[key] = _config_value(value)
    return config


DEFAULT_UPDATES = 5_000
THREADS_HELP = "torch CPU threads (default 1: small networks gain little from more, and lose much on a busy machine)"


def _set_threads(threads: int) -> None:

    th.set_num_threads(threads)


def _collect_ids(args: argparse.Namespace) -> dict[str, str]:
    kinds = ["random", "replay", "policy", "mixed"] if args.kind == "mixed" else [args.kind]
    return {k: args.name if args.name is not None and k == args.kind else dataset_name(args.env, k) for k in kinds}


#: The arguments each dataset `collect` writes depends on (replay and policy data come from one SAC run).
_SHAPED_BY = {
    "random": ("random_steps",),
    "replay": ("sac_steps",),
    "policy": ("sac_steps", "policy_steps"),
    "mixed": ("random_steps", "sac_steps", "policy_steps"),
}


def _collect_record(args: argparse.Namespace, kind: str) -> dict:
    """What a dataset of ``kind`` records about its making; a rerun reuses it only if this is the same."""
    steps = {name: getattr(args, name) for name in _SHAPED_BY[kind]}
    return {"collect_format": 1, "env": args.env, "part": kind, "seed": args.seed, **steps}


def _reusable(parser: argparse.ArgumentParser, args: argparse.Namespace) -> set[str]:
    """The kinds whose dataset a finished earlier run of this command wrote (refusing any other that is in the way).

    A dataset under its id is a finished write (it is built aside and moved in with one rename), and
    the record inside it says it was collected with these arguments.
    """
    reuse: set[str] = set()
    for kind, dataset_id in _collect_ids(args).items():
        dest = datasets_root(args.root) / dataset_id
        if args.overwrite or not dest.exists():
            continue
        record, wanted = read_record(dataset_id, args.root), _collect_record(args, kind)
        if record == wanted:
            reuse.add(kind)
            continue
        why = (
            "it holds no record of a `sb3-dfbt collect` run"
            if record is None
            else "it was collected with "
            + ", ".join(f"{k}={record.get(k)!r}" for k in wanted if record.get(k) != wanted[k])
        )
        parser.error(
            f"dataset {dataset_id!r} already exists at {dest}, not from `collect` with these arguments ({why}); "
            "pass --overwrite to replace it, or give another --root or --name"
        )
    if {"replay", "policy"} & set(_collect_ids(args)) - reuse:
        reuse -= {"replay", "policy"}  # the policy data needs the SAC run that made the replay data: both again
    if set(_collect_ids(args)) - reuse - {"mixed"}:
        reuse.discard("mixed")  # rebuilt from its parts when any part is collected again
    return reuse


def _collect_steps(args: argparse.Namespace, todo: set[str]) -> int:
    """How many steps the datasets still to write hold (the mixed one repeats its parts)."""
    return sum(
        sum(getattr(args, name) for name in _SHAPED_BY[kind] if kind != "policy" or name != "sac_steps")
        for kind in todo
    )


def _check_collect(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Every argument, the env, the root and its free space, and what an earlier run left: all before any work."""
    require_minari("sb3-dfbt collect (it writes Minari datasets)")
    for name in _SHAPED_BY[args.kind]:
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1 for --kind {args.kind}")
    with _arguments(parser):
        env = check_env(args.env)
        root = check_writable(datasets_root(args.root), "--root")
    args.reuse = _reusable(parser, args)  # before the SAC run, not after it
    todo = set(_collect_ids(args)) - args.reuse
    try:
        check_free_space(root, env.dataset_bytes_at_least(_collect_steps(args, todo)), f"collect --kind {args.kind}")
    except DiskFullError as exc:
        parser.error(str(exc))


def _write_part(args: argparse.Namespace, kind: str, episodes: list[Episode], overwrite: bool) -> None:
    dataset_id = _collect_ids(args)[kind]
    path = write_minari_dataset(
        dataset_id,
        episodes,
        args.env,
        root=args.root,
        algorithm_name=f"sb3-dfbt collect {kind}",
        overwrite=overwrite,
        record=_collect_record(args, kind),
    )
    print(f"{dataset_id}: {len(episodes)} episodes, {sum(len(e) for e in episodes)} steps -> {path}")


def _collect(args: argparse.Namespace) -> int:
    """Collect and write each dataset as soon as it is ready; reuse those a finished earlier run wrote."""
    _set_threads(args.threads)
    ids, reuse = _collect_ids(args), set[str](getattr(args, "reuse", ()))
    for kind in sorted(reuse):
        print(f"{ids[kind]}: already collected with these arguments (reused) -> {datasets_root(args.root) / ids[kind]}")
    parts: dict[str, list[Episode]] = {}
    if "random" in ids and "random" not in reuse:
        parts["random"] = collect_random(args.env, args.random_steps, args.seed, not args.no_progress)
        _write_part(args, "random", parts["random"], args.overwrite)
    sac_kinds = [k for k in ("replay", "policy") if k in ids and k not in reuse]
    if sac_kinds:
        mixed = collect_mixed(
            args.env,
            random_steps=0,  # collected above, with the same seed collect_mixed would use
            sac_steps=args.sac_steps,
            policy_steps=args.policy_steps if "policy" in ids else 0,
            seed=args.seed,
            progress=not args.no_progress,
        )
        if mixed.info.get("policy_mean_return") is not None:
            print(f"trained policy: mean return {mixed.info['policy_mean_return']:.1f} over its complete episodes")
        for kind in sac_kinds:
            parts[kind] = getattr(mixed, kind)
            _write_part(args, kind, parts[kind], args.overwrite or (datasets_root(args.root) / ids[kind]).exists())
    if "mixed" in ids and "mixed" not in reuse:
        episodes = [
            ep
            for kind in ("random", "replay", "policy")
            for ep in (parts[kind] if kind in parts else load_episodes(ids[kind], root=args.root)[0])
        ]
        _write_part(args, "mixed", episodes, args.overwrite or (datasets_root(args.root) / ids["mixed"]).exists())
    return 0


def _pretrain_config(args: argparse.Namespace) -> dict:

    config = parse_config(args.config)
    return {**PAPER_CONFIG, **config} if args.paper_size else config


def _check_pretrain(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    require_minari("sb3-dfbt pretrain (it reads a Minari dataset)")
    if args.updates is None and args.minutes is None:
        args.updates = DEFAULT_UPDATES  # a budget the user gives is the budget: --minutes alone runs for the minutes
    if args.val_fraction + args.test_fraction >= 1.0:
        parser.error(
            f"--val-fraction {args.val_fraction} + --test-fraction {args.test_fraction} leave no training episodes"
        )
    if args.horizon > MAX_DIM:
        parser.error(f"--horizon {args.horizon} is larger than {MAX_DIM}")
    if args.out.is_dir() or str(args.out).endswith(os.sep):
        parser.error(f"--out {args.out} is a folder; give the checkpoint file, e.g. {args.out / 'belief.pt'}")
    try:
        check_config(belief_class(args.model), _pretrain_config(args))
    except (TypeError, ValueError) as exc:
        parser.error(f"--model {args.model} --config: {exc}")
    with _arguments(parser):
        check_writable(args.out.parent, "--out's folder")
        if args.log_dir is not None:
            check_writable(args.log_dir, "--log-dir")
    try:
        find_dataset(args.dataset, args.root)
    except FileNotFoundError as exc:
        parser.error(str(exc))


def _pretrain(args: argparse.Namespace) -> int:
    """Lock --out (one run per checkpoint), read the dataset and build the belief, then train."""
    _set_threads(args.threads)
    with exclusive_lock(args.out, what="pretrain --out"):
        with _arguments(args.command_parser):  # the dataset and the config the user gave
            prepared = prepare_pretraining(
                args.dataset,
                args.model,
                args.horizon,
                root=args.root,
                config=_pretrain_config(args),
                val_fraction=args.val_fraction,
                test_fraction=args.test_fraction,
                seed=args.seed,
            )
        result = run_pretraining(
            prepared,
            max_updates=args.updates,
            time_budget_s=None if args.minutes is None else 60.0 * args.minutes,
            batch_size=args.batch_size,
            lr=args.lr,
            checkpoint_path=args.out,
            log_dir=args.log_dir,
            resume_path=resume_path_for(args.out) if args.resume else None,
        )
    best = "n/a" if result.best_val_mse is None else f"{result.best_val_mse:.4f}"
    guess = "n/a" if result.no_change_val_mse is None else f"{result.no_change_val_mse:.4f}"
    print(
        f"{type(prepared.belief).__name__}: {result.updates} updates in {result.train_seconds:.0f} s; "
        f"best validation forecast MSE {best} (state-does-not-change guess: {guess}) -> {args.out}"
    )
    return 0


def _check_eval_belief(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    require_minari("sb3-dfbt eval-belief (it reads the checkpoints' Minari dataset)")
    horizons = {}
    for path in args.checkpoints:
        try:
            horizons[path] = read_checkpoint(path)["horizon"]
        except (FileNotFoundError, ValueError) as exc:
            parser.error(str(exc))
    longest = max(horizons.values())
    too_long = [h for h in args.horizons if h > longest]
    if too_long:
        parser.error(
            f"--horizons {too_long} exceed every checkpoint's horizon (the longest is {longest}); give "
            f"horizons up to {longest}"
        )
    with _arguments(parser):
        check_writable(args.out, "--out")


def _eval_belief(args: argparse.Namespace) -> int:
    """Score the checkpoints; what `evaluate_checkpoints` refuses is about them and the dataset: usage errors."""
    with _arguments(args.command_parser):
        evaluate_checkpoints(
            args.checkpoints,
            dataset=args.dataset,
            root=args.root,
            horizons=args.horizons,
            n_windows=args.windows,
            out_dir=args.out,
            latency_delays=args.latency,
        )
    return 0


def parse_delay_arg(text: str):
    """``8`` -> 8, ``1,8`` or ``1:8`` -> (1, 8), ``0`` -> 0 (no delay); anything else is an ``argparse`` error."""

    try:
        parts = [int(p) for p in text.replace(":", ",").split(",")]
        if parts != [0]:
            parse_delay(parts[0] if len(parts) == 1 else parts)
        value = parts[0] if len(parts) == 1 else tuple(parts)
    except (TypeError, ValueError) as err:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give a delay like 8, a range like 1,8 (or 1:8), or 0 for none ({err})"
        ) from None
    return value


#: The algorithms that act on the Dict DelayedObservation itself (and load with it).
DICT_ENV_ALGOS = ("bpql", "adrl")


def build_eval_env(
    env_id: str,
    algo: str,
    delay: DelaySpec,
    arrival: Arrival = "ordered",
    belief: str | None = None,
    flatten: bool = False,
) -> gym.Env:
    """The env each kind of agent acts in: Dict for BPQL and ADRL, belief states for DFBT-SAC, flat for A-SAC."""

    if delay == 0:
        method = "SAC (no delay)"
    elif algo == "dfbt_sac" or (algo == "sac" and belief):
        if not belief:
            raise SystemExit("--belief CHECKPOINT is needed: DFBT-SAC acts on a belief's forecasts")
        method = "DFBT-SAC" if algo == "dfbt_sac" else "SAC on recursive belief"  # either takes any belief checkpoint
    elif algo in DICT_ENV_ALGOS:
        method = algo.upper()
    elif not flatten:
        raise SystemExit("plain SAC in a delayed env needs --flatten (A-SAC) or --belief (SAC on a belief)")
    else:
        method = "A-SAC"
    beliefs = {"dfbt": belief, "recursive": belief}
    return method_env(env_id, method, delay, beliefs=beliefs, arrival=arrival, device="auto")


def _check_evaluate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if not args.model.is_file():
        parser.error(f"no saved model at {args.model}; give the .zip that model.save() wrote")
    if args.references is not None and not args.references.is_file():
        parser.error(f"no references file at {args.references}")
    if args.belief is not None and not Path(args.belief).is_file():
        parser.error(f"no belief checkpoint at {args.belief}")


def _load_agent(algo: str, path: Path, env: gym.Env | None = None) -> BaseAlgorithm:
    """``path`` loaded as ``--algo``'s class, or an error that names the likely fix."""
    classes: dict[str, type[BaseAlgorithm]] = {**ALGOS, "sac": SAC}
    try:
        return load_agent_file(classes[algo], path, env=env)
    except UnsafeAgentFileError:
        raise  # a usage error that names the entry and the opt-in, not a wrong --algo
    except (KeyError, ValueError, AttributeError) as e:
        # SB3 fails deep inside load() when the file's parameters are another algorithm's.
        raise SystemExit(
            f"{path} does not load as {classes[algo].__name__} ({type(e).__name__}: {e}); "
            f"give the --algo that saved it (one of {', '.join(classes)})"
        ) from e


def _evaluate(args: argparse.Namespace) -> int:

    belief = args.belief
    if belief is None and args.algo == "dfbt_sac":
        # The belief saved with the agent (fine-tuned weights included), else the checkpoint it was trained with.
        agent = _load_agent(args.algo, args.model)
        assert isinstance(agent, DFBTSAC)
        belief = agent.belief if agent.belief is not None else agent.belief_checkpoint
    with _arguments(args.command_parser):  # the env, delay and belief the user named
        env = build_eval_env(args.env, args.algo, args.delay, arrival=args.arrival, belief=belief, flatten=args.flatten)
    # An explicit --belief is what the user asked for: loading with the env would put the agent's own belief into it.
    with_env = args.algo in DICT_ENV_ALGOS or (args.algo == "dfbt_sac" and args.belief is None)
    model = _load_agent(args.algo, args.model, env=env if with_env else None)
    returns = evaluate_returns(model, env, args.episodes, args.seed)
    line = (
        f"{args.model}: return {np.mean(returns):.1f} ± {np.std(returns):.1f} over {args.episodes} "
        f"episodes (seeds {args.seed}+)"
    )
    if args.references:
        with _arguments(args.command_parser):
            ref = load_references(args.references, args.env)
        line += (
            f"; normalised {normalized_return(float(np.mean(returns)), ref['random_return'], ref['sac_return']):.3f}"
        )
        line += (
            f" (R_random {ref['random_return']:.1f}, R_sac {ref['sac_return']:.1f}, measured {ref['measured']['date']})"
        )
    print(line)
    return 0


def _check_demo(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Minari, the env (Box spaces) and the --out folder, before minutes of collection."""
    require_minari("sb3-dfbt demo (it writes a Minari dataset)")
    with _arguments(parser):
        check_env(args.env)
        check_writable(args.out, "--out")


def _demo(args: argparse.Namespace) -> int:

    _set_threads(args.threads)
    budget = DemoBudget(agent_steps=args.steps, pretrain_updates=args.pretrain_updates, episodes=args.episodes)
    if args.quick:
        budget = DemoBudget(
            random_steps=1_000,
            sac_data_steps=1_000,
            policy_steps=600,
            pretrain_updates=100,
            agent_steps=600,
            eval_every=300,
            episodes=2,
            sac_kwargs=dict(learning_starts=200),
        )
    run_demo(
        env_id=args.env,
        delay=args.delay,
        out=args.out,
        seed=args.seed,
        jobs=args.jobs,
        budget=budget,
        progress=not args.no_progress,
    )
    return 0


#: What each ``collect --kind`` costs with the default budgets, on one CPU core. Measured: the default
#: mixed collection of Pendulum-v1 took 9.3 minutes; nearly all of it is the SAC run (its gradient
#: updates, the same networks for every env), while random and policy steps are env steps only.
COLLECT_TIME = (
    "Time with the default budgets, on one CPU core (--threads 1): the default Pendulum-v1 collection "
    "(--kind mixed) took 9.3 minutes, nearly all of it the 40000-step SAC run, so "
    "--kind random: under a minute; --kind replay: about 9 minutes (the SAC run); "
    "--kind policy: about 9 minutes (the same SAC run, then its rollouts); --kind mixed: about 9.3 minutes. "
    "Other envs take the same order (SAC's updates dominate; a slow simulator adds to it); "
    "the time grows with --sac-steps. In a log (stderr not a terminal) progress is a plain line every 10%."
)


def _add_collect(sub: argparse._SubParsersAction) -> None:
    collect = sub.add_parser(
        "collect",
        help="collect an offline dataset (Minari format) with no network",
        description="Collect offline datasets for belief pretraining: random actions, a SAC run's replay "
        "buffer, that SAC's rollouts, or all three mixed (D4RL-style). " + COLLECT_TIME,
    )
    collect.add_argument("--env", required=True, help="Gymnasium env id, e.g. HalfCheetah-v5")
    collect.add_argument(
        "--kind",
        choices=["random", "replay", "policy", "mixed"],
        default="mixed",
        help="random actions, a SAC run's replay buffer, trained-policy rollouts, or all three (also written "
        "separately; default %(default)s)",
    )
    collect.add_argument(
        "--random-steps", type=nonnegative_int, default=20_000, help="uniform-random steps (default %(default)s)"
    )
    collect.add_argument(
        "--sac-steps",
        type=nonnegative_int,
        default=40_000,
        help="length of the SAC run behind replay/policy data (default %(default)s; most of the time)",
    )
    collect.add_argument(
        "--policy-steps",
        type=nonnegative_int,
        default=20_000,
        help="rollout steps of the trained SAC policy (default %(default)s)",
    )
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument(
        "--root", type=Path, help="datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"
    )
    collect.add_argument("--name", type=dataset_id_arg, help="dataset id for --kind (default sb3-dfbt/<env>-<kind>-v0)")
    collect.add_argument("--overwrite", action="store_true", help="replace a dataset of the same id")
    collect.add_argument("--threads", type=positive_int, default=1, help=THREADS_HELP)
    collect.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress output (otherwise a bar on a terminal, a plain line every 10%% in a log)",
    )
    collect.set_defaults(func=_collect, check=_check_collect)


def _add_pretrain(sub: argparse._SubParsersAction) -> None:
    pre = sub.add_parser("pretrain", help="train a belief model on a Minari dataset and save a checkpoint")
    pre.add_argument("--dataset", required=True, help="Minari dataset id or folder")
    pre.add_argument("--root", type=Path, help="datasets folder for ids")
    pre.add_argument("--model", default="dfbt", help="dfbt, mlp (DATS-like), rnn (D-Dreamer-like), ar (D-SAC-like)")
    pre.add_argument("--horizon", type=positive_int, required=True, help="largest delay the belief must serve")
    pre.add_argument("--out", type=Path, required=True, help="checkpoint file to write")
    pre.add_argument(
        "--updates",
        type=positive_int,
        help=f"gradient updates (default {DEFAULT_UPDATES} when --minutes is not given; with --minutes: "
        "whichever ends first)",
    )
    pre.add_argument("--minutes", type=positive_float, help="wall-clock training budget")
    pre.add_argument("--batch-size", type=positive_int, default=64)
    pre.add_argument(
        "--lr",
        type=positive_float,
        help="peak learning rate (default: the model's own, 2e-3 for transformers, 1e-3 else)",
    )
    pre.add_argument(
        "--val-fraction", type=fraction, default=0.1, help="share of episodes held out for checkpoint selection"
    )
    pre.add_argument(
        "--test-fraction",
        type=fraction,
        default=0.0,
        help="share of episodes held out before training and selection (eval-belief then scores on them)",
    )
    pre.add_argument("--seed", type=int, default=0)
    pre.add_argument(
        "--config", nargs="*", default=[], metavar="KEY=VALUE", help="model config, e.g. d_model=64 use_rewards=false"
    )
    pre.add_argument(
        "--paper-size", action="store_true", help="DFBT at the paper's size (256 wide, 10 layers, dropout 0.1)"
    )
    pre.add_argument("--threads", type=positive_int, default=1, help=THREADS_HELP)
    pre.add_argument("--log-dir", type=Path, help="TensorBoard folder")
    pre.add_argument(
        "--resume",
        action="store_true",
        help="keep the training state in OUT.state as it trains and go on from it if it is there: a pretraining "
        "that was stopped resumes when run again with the same arguments",
    )
    pre.set_defaults(func=_pretrain, check=_check_pretrain)


def _add_eval_belief(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser("eval-belief", help="L1 forecast error per horizon on held-out episodes: table and plot")
    ev.add_argument("checkpoints", nargs="+", type=Path)
    ev.add_argument(
        "--dataset", help="Minari dataset id or folder (default: the one the first checkpoint was trained on)"
    )
    ev.add_argument("--root", type=Path)
    ev.add_argument("--horizons", type=positive_int, nargs="+", default=[1, 8, 32, 64, 128])
    ev.add_argument("--windows", type=positive_int, default=2048, help="held-out windows to score")
    ev.add_argument(
        "--latency", type=positive_int, nargs="*", default=[8, 32, 128], help="delays for the batch-1 latency column"
    )
    ev.add_argument("--out", type=Path, default=Path("belief_eval"), help="folder for the table, CSV and plot")
    ev.set_defaults(func=_eval_belief, check=_check_eval_belief)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    ev2 = sub.add_parser("evaluate", help="return (and normalised return) of a trained agent in the delayed env")
    ev2.add_argument("model", type=Path, help="saved SB3 model (.zip)")
    ev2.add_argument("--algo", choices=[*ALGO_NAMES, "sac"], required=True)
    ev2.add_argument("--env", required=True)
    ev2.add_argument("--delay", type=parse_delay_arg, default=0, help="Δ, or low,high for U(low, high); 0 = no delay")
    ev2.add_argument("--arrival", choices=["ordered", "independent"], default="ordered")
    ev2.add_argument("--belief", help="belief checkpoint (DFBT-SAC, or SAC on a belief)")
    ev2.add_argument("--flatten", action="store_true", help="the flattened augmented state (A-SAC)")
    ev2.add_argument("--episodes", type=positive_int, default=10)
    ev2.add_argument(
        "--seed", type=nonnegative_int, default=10_000, help="first evaluation seed (keep clear of training seeds)"
    )
    ev2.add_argument("--references", type=Path, help="references JSON (R_random, R_sac) for the normalised return")
    ev2.set_defaults(func=_evaluate, check=_check_evaluate)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser(
        "demo",
        help="the whole pipeline on delayed Pendulum-v1: collect, pretrain DFBT, train DFBT-SAC, BPQL, A-SAC "
        "and SAC, compare",
    )
    demo.add_argument("--env", default="Pendulum-v1", help="Gymnasium env id (Box spaces)")
    demo.add_argument("--delay", type=positive_int, default=16, help="constant delay Δ")
    demo.add_argument("--steps", type=positive_int, default=6_000, help="env steps per agent")
    demo.add_argument(
        "--pretrain-updates",
        type=positive_int,
        default=DemoBudget.pretrain_updates,
        help="DFBT pretraining budget, in updates (the same belief on any machine; default %(default)s)",
    )
    demo.add_argument("--episodes", type=positive_int, default=10, help="final evaluation episodes per agent")
    demo.add_argument("--jobs", type=positive_int, default=2, help="agents trained at once (one thread each)")
    demo.add_argument(
        "--out", type=Path, default=Path("demo_results"), help="folder for data, belief, agents, table and plots"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument(
        "--quick", action="store_true", help="a 1-minute smoke run with tiny budgets (the numbers mean nothing)"
    )
    demo.add_argument("--threads", type=positive_int, default=1, help=THREADS_HELP + " (the demo's own process)")
    demo.add_argument("--no-progress", action="store_true")
    demo.set_defaults(func=_demo, check=_check_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-dfbt", description="Reinforcement learning with delayed observations.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")

    _add_collect(sub)
    _add_pretrain(sub)
    _add_eval_belief(sub)
    _add_evaluate(sub)
    _add_demo(sub)
    for command_parser in sub.choices.values():
        command_parser.set_defaults(command_parser=command_parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, check every argument before any work, run; bad input ends as a usage error (exit 2), not a traceback.

    A full disk, an output locked by another run or a missing optional dependency (the ``pip install
    "sb3-dfbt[...]"`` to run) ends in one line (exit 1); any other error is a bug and keeps its traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    sub: argparse.ArgumentParser = args.command_parser  # the command's own parser, for its usage line
    try:
        if getattr(args, "check", None) is not None:
            args.check(sub, args)
        return args.func(args)
    except RUN_ERRORS as exc:
        sub.exit(1, f"{sub.prog}: error: {exc}\n")
    except USER_ERRORS as exc:
        sub.error(str(exc))
