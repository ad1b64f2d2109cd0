"""Per-step cost of DelayedObservation against the bare env, measured side by side.

    python benchmarks/wrapper_overhead.py            # HalfCheetah-v5, Δ=32 and U(1,32), both arrival modes
    python benchmarks/wrapper_overhead.py --rounds 3 --steps 1000   # quick look

The configurations run interleaved, round after round, on the same pre-drawn actions, so
drift on a shared machine hits them alike; each round gives each wrapped configuration a
ratio to the bare env of the same round, and the table reports medians. Writes
``results/wrapper_overhead.{md,csv,png}`` next to this script (``--results`` puts them elsewhere).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from sb3_dfbt import DelayedObservation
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
CONFIGS: list[tuple[str, dict | None]] = [
    ("bare env", None),
    ("Δ=32", dict(delay=32)),
    ("U(1,32) ordered", dict(delay=(1, 32), arrival="ordered")),
    ("U(1,32) independent", dict(delay=(1, 32), arrival="independent")),
    ("Δ=32 flatten", dict(delay=32, flatten=True)),
]


def make(env_id: str, kwargs: dict | None) -> gym.Env:
    env = gym.make(env_id)
    return env if kwargs is None else DelayedObservation(env, **kwargs)


def steps_per_second(env: gym.Env, actions: np.ndarray, seed: int) -> float:
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=5000, help="env steps per configuration per round")
    parser.add_argument("--results", type=Path, default=RESULTS, help="where the table and plot go")
    args = parser.parse_args()

    envs = {name: make(args.env, kwargs) for name, kwargs in CONFIGS}
    rng = np.random.default_rng(0)
    space = envs["bare env"].action_space
    actions = rng.uniform(space.low, space.high, size=(args.steps, *space.shape)).astype(np.float32)
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for env in envs.values():  # warm-up: first-call costs out of the timings
        steps_per_second(env, actions[:200], seed=0)
    for r in tqdm(range(args.rounds), desc="rounds"):
        order = list(envs) if r % 2 == 0 else list(reversed(envs))  # alternate order against drift
        for name in order:
            rates[name].append(steps_per_second(envs[name], actions, seed=r))

    bare = rates["bare env"]
    rows = []
    for name, values in rates.items():
        ratios = [v / b for v, b in zip(values, bare, strict=True)]
        per_step_us = [1e6 / v - 1e6 / b for v, b in zip(values, bare, strict=True)]
        rows.append(
            dict(
                config=name,
                steps_per_s=statistics.median(values),
                ratio_to_bare=statistics.median(ratios),
                overhead_us_per_step=statistics.median(per_step_us),
            )
        )

    stem = args.results / "wrapper_overhead"
    lines = header(
        f"DelayedObservation overhead on {args.env}",
        f"{args.rounds} interleaved rounds of {args.steps} steps with the same uniform-random actions; medians over "
        "rounds",
        command=script_command(__file__),
        machine=machine_description(versions=["gymnasium"]),
    )
    lines += markdown_table(
        [
            {
                "configuration": r["config"],
                "steps/s": r["steps_per_s"],
                "ratio to bare env": r["ratio_to_bare"],
                "overhead (µs/step)": r["overhead_us_per_step"],
            }
            for r in rows
        ],
        align="lrrr",
        formats={"steps/s": ",.0f", "ratio to bare env": ".3f", "overhead (µs/step)": ".1f"},
    )
    write_markdown(stem.with_suffix(".md"), lines)
    write_csv(stem.with_suffix(".csv"), rows)

    fig = new_figure((7, 3.5))
    ax = fig.subplots()
    names = [r["config"] for r in rows]
    ax.barh(names, [r["steps_per_s"] for r in rows], color=["grey"] + ["tab:blue"] * (len(rows) - 1))
    for i, r in enumerate(rows):
        ax.text(r["steps_per_s"], i, f" {r['ratio_to_bare']:.2f}×", va="center")
    ax.invert_yaxis()
    ax.set_xlabel("env steps per second (median over rounds)")
    ax.set_title(f"DelayedObservation overhead, {args.env}")
    fig.tight_layout()
    save_figure(fig, stem.with_suffix(".png"))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
