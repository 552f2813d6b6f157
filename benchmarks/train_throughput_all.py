"""Training throughput on every paper task, against raw MuJoCo on the same states (issue #10).

    .venv/bin/python benchmarks/train_throughput_all.py [--budget 2000000] [--threads 2]
        [--envs ...]

For each task, one `prhea train` run from scratch (the native learner, seed 0), then right
after it `prhea bench --checkpoint RUN` on the states of a p-RHEA episode played with that
run's networks: training steps/s divided by raw MuJoCo's steps/s there is the task's share
of raw speed (issue #10's bar: >= 0.85). The table goes into the TRAIN_THROUGHPUT_ALL section
of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from docsection import write_section
from train_throughput import bench, train

TASKS = ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "InvertedPendulum-v5",
         "InvertedDoublePendulum-v5", "Swimmer-v5", "Walker2d-v5"]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=2_000_000, help="simulator steps per run")
    parser.add_argument("--threads", type=int, default=2, help="threads of training and bench")
    parser.add_argument("--envs", nargs="+", default=TASKS, help="tasks (default: the paper's 8)")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp())
    lines = [
        f"Command: `.venv/bin/python benchmarks/train_throughput_all.py --budget {args.budget} "
        f"--threads {args.threads}`: per task, `prhea train ENV --budget {args.budget} --seed 0` "
        f"(native learner, {args.threads} threads) from scratch, then `prhea bench ENV "
        "--checkpoint RUN` right after it on the states of a p-RHEA episode played with the "
        "run's networks (NG = 5).",
        "",
        "| task | simulator steps | wall s | training steps/s | learning: share of wall time "
        "| raw MuJoCo steps/s (p-RHEA states) | training / raw | planner / raw |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env in args.envs:
        out = folder / env
        c = train(env, args.budget, "native", args.threads, 0, out)
        b = bench(env, args.threads, "--checkpoint", str(out))
        rate, raw = c["sim_steps"] / c["wall_s"], b["raw_mujoco_steps_per_s"]
        row = (
            f"| {env} | {c['sim_steps']:,} | {c['wall_s']:.0f} | {rate:,.0f} "
            f"| {c['learn_s'] / c['wall_s']:.1%} | {raw:,.0f} | {rate / raw:.3f} "
            f"| {b['planner_vs_raw']:.3f} |"
        )
        print(row, file=sys.stderr, flush=True)
        lines.append(row)
    write_section("TRAIN_THROUGHPUT_ALL", lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
