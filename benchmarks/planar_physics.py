"""What a saved episode of a planar task does to its body, step window by step window.

    .venv/bin/python benchmarks/planar_physics.py EPISODE [--window 100] [--section NAME]

EPISODE is a trajectory `.npz` (a finished grid episode, `prhea play --save-trajectories`)
or a grid's `episodeI.partial.npz` (an episode under way). The actions are replayed in a
fresh `gymnasium.make` from the episode's reset seed, and each window of steps reports the
mean reward, the forward speed and the root's pitch (qpos[2], in turns) at its end, the
largest |qvel| in it (the root's slides included, so m/s and rad/s alike), and the
warnings MuJoCo raised. Made for issue #10's RHEA H=50 on HalfCheetah-v5, whose planner
drives the body past what the physics holds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from docsection import write_section


def load_episode(path: Path) -> tuple[str, dict, int, np.ndarray, np.ndarray]:
    """(env_id, env_kwargs, seed, actions, rewards) of a trajectory or a partial file."""
    with np.load(path, allow_pickle=False) as f:
        if "header" in f.files:  # a partial episode: its settings are in the JSON header
            header = json.loads(bytes(f["header"]).decode())
            setup = header["setup"]
            return (
                setup["env_id"], setup["env_kwargs"], int(header["seed"]),
                f["actions"], f["rewards"],
            )  # fmt: skip
        kwargs = json.loads(str(f["env_kwargs"])) if "env_kwargs" in f.files else {}
        return str(f["env_id"]), kwargs, int(f["seed"]), f["actions"], f["rewards"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episode", type=Path, help="a trajectory .npz or a partial episode")
    parser.add_argument("--window", type=int, default=100, help="steps per row")
    parser.add_argument("--section", help="a marked section of docs/benchmarks.md to replace")
    args = parser.parse_args()
    env_id, env_kwargs, seed, actions, saved = load_episode(args.episode)
    env = gym.make(env_id, **env_kwargs)
    env.reset(seed=seed)
    data = env.unwrapped.data
    rows, rewards, fastest, warnings = [], [], 0.0, 0
    for t, action in enumerate(actions, start=1):
        before = [w.number for w in data.warning]
        _, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        fastest = max(fastest, float(np.abs(data.qvel).max()))
        warnings += sum(w.number - b for w, b in zip(data.warning, before, strict=True))
        if t % args.window == 0 or t == len(actions) or terminated or truncated:
            window = rewards[-(t - len(rows) * args.window) :]
            rows.append(
                f"| {t - len(window) + 1}-{t} | {np.mean(window):.2f} | {sum(rewards):.1f} "
                f"| {info.get('x_velocity', float('nan')):.1f} "
                f"| {data.qpos[2] / (2 * math.pi):+.1f} | {fastest:.1f} | {warnings} |"
            )
            fastest, warnings = 0.0, 0
        if terminated or truncated:
            break
    env.close()
    replayed = float(np.sum(rewards))
    if len(rewards) != len(actions):
        print(
            f"the replay ended after {len(rewards)} of the episode's {len(actions)} steps",
            file=sys.stderr,
        )
    lines = [
        f"Command: `.venv/bin/python benchmarks/planar_physics.py {args.episode}"
        + (f" --window {args.window}" if args.window != 100 else "")
        + (f" --section {args.section}" if args.section else "")
        + "`.",
        "",
        f"{env_id}, reset seed {seed}, {len(rewards)} steps replayed in a fresh "
        f"`gymnasium.make`: return {replayed!r} (saved with the episode: "
        f"{float(np.sum(saved[: len(rewards)]))!r}).",
        "",
        "| steps | mean reward | return so far | forward speed at the end (m/s) "
        "| root pitch at the end (turns) | largest abs(qvel) | MuJoCo warnings |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]
    print("\n".join(lines))
    if args.section:
        write_section(args.section, lines)


if __name__ == "__main__":
    main()
