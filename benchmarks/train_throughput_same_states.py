"""Training throughput against raw MuJoCo on the states the training itself visits (#10).

    .venv/bin/python benchmarks/train_throughput_same_states.py [--cycles 200] [--threads 2]
        [--use ENV=RUN_DIR ...] [--budget 2000000] [--envs ...] [--section NAME]

For each task, `prhea bench ENV --training RUN --cycles N --json`: N cycles of the run's own
training loop (planning, executed steps, learning) on a copy of the run, each followed by
raw MuJoCo (`mujoco.rollout`, the same threads) on the state the next cycle starts from, so
that both see the same states and the same machine noise. RUN is `--use ENV=RUN_DIR` (a
finished run, say the grid's) or else a `prhea train ENV --budget B --seed 0` made here
from scratch. Training steps/s over raw MuJoCo's is the task's share of raw speed (issue
#10's bar: >= 0.85); the table goes into the NAME section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from docsection import write_section

TASKS = ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "InvertedPendulum-v5",
         "InvertedDoublePendulum-v5", "Swimmer-v5", "Walker2d-v5"]  # fmt: skip


def prhea(*args: str) -> str:
    command = [sys.executable, "-m", "prhea.cli", *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=200, help="training cycles to time per task")
    parser.add_argument("--threads", type=int, default=2, help="threads of training and bench")
    parser.add_argument(
        "--budget",
        type=int,
        default=2_000_000,
        help="simulator steps of a run trained here (no --use)",
    )
    parser.add_argument("--envs", nargs="+", default=TASKS, help="tasks (default: the paper's 8)")
    parser.add_argument(
        "--use",
        nargs="+",
        default=[],
        metavar="ENV=RUN_DIR",
        help="finished runs to bench instead of training one here",
    )
    parser.add_argument(
        "--section", default="TRAIN_SAME_STATES", help="section of docs/benchmarks.md to write"
    )
    args = parser.parse_args()
    runs = dict(item.split("=", 1) for item in args.use)
    folder = Path(tempfile.mkdtemp())
    command = f".venv/bin/python benchmarks/train_throughput_same_states.py --cycles {args.cycles} "
    command += f"--threads {args.threads} --envs {' '.join(args.envs)}"
    if runs:
        command += " --use " + " ".join(f"{env}={run}" for env, run in runs.items())
    lines = [
        f"Command: `{command}`. Per task, `prhea bench ENV --training RUN --cycles "
        f"{args.cycles} --threads {args.threads}`: the run's own training loop and raw MuJoCo "
        "alternate cycle by cycle on the states the training visits.",
        "",
        "| task | run | simulator steps of the run | training steps/s | learning: share "
        "| raw MuJoCo steps/s (same states) | training / raw |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in args.envs:
        run = runs.get(env)
        if run is None:
            run = str(folder / env)
            prhea("train", env, "--budget", str(args.budget), "--seed", "0", "--threads",
                  str(args.threads), "--out", run, "--no-progress")  # fmt: skip
        trained = json.loads(prhea("bench", env, "--training", run, "--cycles", str(args.cycles),
                                   "--threads", str(args.threads), "--json"))  # fmt: skip
        steps = int((Path(run) / "progress.csv").read_text().splitlines()[-1].split(",")[0])
        label = run if env in runs else f"trained here, {args.budget:,} steps"
        row = (
            f"| {env} | {label} | {steps:,} | {trained['training_steps_per_s']:,.0f} "
            f"| {trained['learning_share']:.1%} | {trained['raw_mujoco_steps_per_s']:,.0f} "
            f"| {trained['training_vs_raw']:.3f} |"
        )
        print(row, file=sys.stderr, flush=True)
        lines.append(row)
    write_section(args.section, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
