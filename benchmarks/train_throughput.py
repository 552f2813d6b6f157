"""Training throughput against raw MuJoCo, and learning's share of the wall time (issue #3).

    .venv/bin/python benchmarks/train_throughput.py [--env Hopper-v5] [--budget 2000000]
        [--learners native jax] [--threads 2] [--seed 0] [--keep DIR] [--section NAME]

For each learner, one `prhea train` run from scratch with the same seed and budget; its
checkpoint's counters give simulator steps per wall second and learn_s / wall_s. Then, in
the same session, `prhea bench` gives the raw-MuJoCo figure on the states of a p-RHEA episode
played with the first run's networks (`--checkpoint`) and on the states of a RHEA episode
(NG = 5, as in training). The table goes into the NAME section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from docsection import write_section

from prhea import checkpoint


def train(env: str, budget: int, learner: str, threads: int, seed: int, out: Path) -> dict:
    command = [sys.executable, "-m", "prhea.cli", "train", env, "--budget", str(budget)]
    command += ["--learner", learner, "--threads", str(threads), "--seed", str(seed)]
    started = time.perf_counter()
    subprocess.run([*command, "--out", str(out), "--no-progress"], check=True)
    header = checkpoint.load(out)[0]
    counters = header["counters"]
    counters["process_s"] = time.perf_counter() - started
    counters["learning_cycles"] = counters["updates"] // header["config"]["updates_per_cycle"]
    return counters


def bench(env: str, threads: int, *extra: str) -> dict:
    command = [sys.executable, "-m", "prhea.cli", "bench", env, "--json"]
    command += ["--threads", str(threads), *extra]
    return json.loads(subprocess.run(command, capture_output=True, text=True, check=True).stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5", help="task to train and bench")
    parser.add_argument("--budget", type=int, default=2_000_000, help="simulator steps per run")
    parser.add_argument(
        "--learners",
        nargs="+",
        default=["native", "jax"],
        help="one run per learner (`prhea train --learner`); the first one's networks play "
        "the bench episode",
    )
    parser.add_argument("--threads", type=int, default=2, help="threads of training and bench")
    parser.add_argument("--seed", type=int, default=0, help="seed of every run")
    parser.add_argument("--keep", type=Path, default=None, help="keep the runs in this folder")
    parser.add_argument(
        "--section", default="TRAIN_THROUGHPUT", help="section of docs/benchmarks.md to write"
    )
    args = parser.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp())
    runs = {}
    for learner in args.learners:
        out = folder / f"{args.env}-{learner}-{args.budget}"
        runs[learner] = train(args.env, args.budget, learner, args.threads, args.seed, out)
        print(learner, runs[learner], file=sys.stderr)
    first = folder / f"{args.env}-{args.learners[0]}-{args.budget}"
    prhea_states = bench(args.env, args.threads, "--checkpoint", str(first))
    rhea_states = bench(args.env, args.threads, "--generations", "5")
    raw_p, raw_r = prhea_states["raw_mujoco_steps_per_s"], rhea_states["raw_mujoco_steps_per_s"]
    command = (
        f"`.venv/bin/python benchmarks/train_throughput.py --env {args.env} --budget "
        f"{args.budget} --learners {' '.join(args.learners)} --threads {args.threads} "
        f"--seed {args.seed}`"
    )
    lines = [
        f"Command: {command}. Raw MuJoCo (`prhea bench`, {args.threads} threads, NG = 5, "
        f"measured right after the runs): {raw_p:,.0f} steps/s on the states of a p-RHEA "
        f"episode played with the `{args.learners[0]}` run's networks, {raw_r:,.0f} steps/s "
        "on the states of a RHEA episode. The p-RHEA planner alone ran at "
        f"{prhea_states['planner_vs_raw']:.3f} of raw MuJoCo on the same states.",
        "",
        "| learner | simulator steps | cycles | wall s | training steps/s | learning: share of "
        "wall time | learning per learning cycle | training / raw (p-RHEA states) | training / raw "
        "(RHEA states) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for learner, c in runs.items():
        rate = c["sim_steps"] / c["wall_s"]
        lines.append(
            f"| {learner} | {c['sim_steps']:,} | {c['cycles']:,} | {c['wall_s']:.0f} "
            f"| {rate:,.0f} | {c['learn_s'] / c['wall_s']:.1%} "
            f"| {1000 * c['learn_s'] / max(c['learning_cycles'], 1):.1f} ms "
            f"| {rate / raw_p:.3f} | {rate / raw_r:.3f} |"
        )
    write_section(args.section, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
