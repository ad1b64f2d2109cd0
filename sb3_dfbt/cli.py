"""The ``sb3-dfbt`` command line."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def _demo(args: argparse.Namespace) -> int:
    from sb3_dfbt.demo import run_demo

    run_demo(env_id=args.env, episodes=args.episodes, train_steps=args.train_steps, seed=args.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-dfbt", description="Reinforcement learning with delayed observations.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")

    demo = sub.add_parser("demo", help="delayed rollouts on Pendulum-v1 and a short A-SAC run, with a summary table")
    demo.add_argument("--env", default="Pendulum-v1", help="Gymnasium env id (Box spaces)")
    demo.add_argument("--episodes", type=int, default=5, help="evaluation episodes per setting")
    demo.add_argument("--train-steps", type=int, default=10_000, help="A-SAC training steps (0 skips training)")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
