"""What HalfCheetah's value makes of speeds its training never reached (issue #11).

    .venv/bin/python benchmarks/value_by_speed.py
        [--run experiments/paper-lite/HalfCheetah-v5/prhea-h20/seed2/train]
        [--trajectory experiments/paper-lite/HalfCheetah-v5/rhea-h20/seed0/episodes/episode0.npz]
        [--section VALUE_BY_SPEED]

The value of the run's last checkpoint (seed 2 is the shipped prior) is read by forward
speed (observation 8, the torso's x velocity): on the states of its replay buffer, beside
the targets it regressed on, and on the states of a faster episode (by default RHEA H=20's
first paper-lite episode), replayed in a fresh `gymnasium.make`. The table goes into the
`--section` of docs/benchmarks.md (VALUE_BY_SPEED by default).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from docsection import write_section

from prhea.checkpoint import load, params_from
from prhea.nets import value

SPEED = 8  # HalfCheetah-v5's observation index of the torso's forward velocity
BINS = [(-np.inf, 2), (2, 4), (4, 6), (6, 8), (8, 10), (10, 14), (14, np.inf)]


def episode_states(path: Path) -> np.ndarray:
    """The observations of a saved trajectory, replayed from its reset."""
    with np.load(path, allow_pickle=False) as f:
        env_id, seed, actions = str(f["env_id"]), int(f["seed"]), f["actions"]
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    states = [obs]
    for action in actions:
        obs, *_ = env.step(action)
        states.append(obs)
    env.close()
    return np.array(states)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path("experiments/paper-lite/HalfCheetah-v5")
    parser.add_argument("--run", type=Path, default=root / "prhea-h20/seed2/train")
    parser.add_argument(
        "--trajectory", type=Path, default=root / "rhea-h20/seed0/episodes/episode0.npz"
    )
    parser.add_argument(
        "--section",
        default="VALUE_BY_SPEED",
        help="the marked section of docs/benchmarks.md that the table replaces",
    )
    args = parser.parse_args()
    _, arrays = load(args.run)
    size = int(arrays["buffer/size"])
    buffer, targets = arrays["buffer/obs"][:size], arrays["buffer/returns"][:size]
    params = params_from(arrays, buffer.shape[1], arrays["buffer/actions"].shape[1])
    episode = episode_states(args.trajectory)
    v_buffer = np.asarray(value(params, buffer)).reshape(-1)
    v_episode = np.asarray(value(params, episode)).reshape(-1)

    def cells(lo: float, hi: float) -> str:
        b = (buffer[:, SPEED] >= lo) & (buffer[:, SPEED] < hi)
        e = (episode[:, SPEED] >= lo) & (episode[:, SPEED] < hi)
        buffered = (
            f"{b.sum()} | {v_buffer[b].mean():.2f} | {targets[b].mean():.2f}"
            if b.any()
            else "0 | - | -"
        )
        played = f"{e.sum()} | {v_episode[e].mean():.2f}" if e.any() else "0 | -"
        return f"{buffered} | {played}"

    def shown(lo: float, hi: float) -> str:
        return (
            f"< {hi:g}" if lo == -np.inf else (f">= {lo:g}" if hi == np.inf else f"{lo:g}-{hi:g}")
        )

    lines = [
        f"Command: `.venv/bin/python benchmarks/value_by_speed.py --run {args.run} "
        f"--trajectory {args.trajectory}"
        + ("" if args.section == "VALUE_BY_SPEED" else f" --section {args.section}")
        + "`.",
        "",
        "| forward speed (m/s) | buffer states | V on them | their targets | episode states "
        "| V on them |",
        "|---|---|---|---|---|---|",
        *(f"| {shown(lo, hi)} | {cells(lo, hi)} |" for lo, hi in BINS),
    ]
    print("\n".join(lines))
    write_section(args.section, lines)


if __name__ == "__main__":
    main()
