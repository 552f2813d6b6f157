"""Why p-RHEA's policy spread collapses with iCEM over knots: the policy's std, read from
training checkpoints, for each optimiser and control parametrisation.

    .venv/bin/python benchmarks/policy_spread.py --train icem [--env Hopper-v5] [--budget 10000000]
        [--stage 1000000] [--threads 1] [--use NAME=RUN_DIR ...] [--section]

`--train NAME` trains p-RHEA (seed 0, the paper's settings, `--optimizer NAME` or
`NAME:KNOTS:INTERPOLATION` for knots) into `experiments/policy-spread/ENV-NAME` in stages of
`--stage` simulator steps and records the policy's std (exp(log_std), per action
dimension) after each stage. A resumed run is bit-identical to an uninterrupted one, so the
stages change no result. A rerun goes on from the stages already recorded. `--use` adds runs
trained elsewhere (their final checkpoint only). `--section` writes the table into
docs/benchmarks.md (POLICY_SPREAD).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "policy-spread"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--train",
        action="append",
        default=[],
        metavar="NAME",
        help="an optimiser to train with, or OPTIMIZER:KNOTS:INTERPOLATION (repeatable)",
    )
    parser.add_argument("--env", default="Hopper-v5", help="Gymnasium env id")
    parser.add_argument("--budget", type=int, default=10_000_000, help="simulator steps")
    parser.add_argument("--stage", type=int, default=1_000_000, help="steps between readings")
    parser.add_argument("--threads", type=int, default=1, help="planner threads per training")
    parser.add_argument(
        "--use",
        nargs="*",
        default=[],
        metavar="NAME=RUN_DIR",
        help="runs trained elsewhere, read at their final checkpoint",
    )
    parser.add_argument("--section", action="store_true", help="write docs/benchmarks.md")
    args = parser.parse_args()
    for name in args.train:
        if len(name.split(":")) not in (1, 3):
            parser.error(f"--train {name}: give OPTIMIZER or OPTIMIZER:KNOTS:INTERPOLATION")
    for item in args.use:
        if "=" not in item:
            parser.error(f"--use {item}: give NAME=RUN_DIR")
    if not 0 < args.stage <= args.budget:
        parser.error("--stage must be in [1, --budget]")
    for name in args.train:
        train_in_stages(args, name)
    rows = []
    for name in args.train:
        rows += [json.loads(line) for line in spread_file(args.env, name).read_text().splitlines()]
    for item in args.use:
        name, run = item.split("=", 1)
        rows.append(reading(Path(run), name))
    for row in rows:
        print(json.dumps(row))
    if args.section:
        write_doc(args, rows)


def spread_file(env_id: str, name: str) -> Path:
    return OUT / f"{env_id}-{name.replace(':', '-')}" / "spread.jsonl"


def train_in_stages(args: argparse.Namespace, name: str) -> None:
    from prhea.files import atomic_write_bytes
    from prhea.train import TrainConfig, Trainer

    optimizer, *knots = name.split(":")
    settings = {"optimizer": optimizer}
    if knots:
        settings.update(knots=int(knots[0]), interpolation=knots[1])
    record = spread_file(args.env, name)
    run_dir = record.parent / "train"
    done = record.read_text().splitlines() if record.exists() else []
    reached = max((json.loads(line)["sim_steps"] for line in done), default=0)
    for budget in [*range(args.stage, args.budget, args.stage), args.budget]:
        if budget <= reached:
            continue
        if (run_dir / "checkpoint.npz").exists():
            trainer = Trainer.resume(run_dir, args.threads, budget=budget)
        else:
            config = TrainConfig(env_id=args.env, seed=0, budget=budget, **settings)
            trainer = Trainer.create(config, run_dir, args.threads)
        counters = trainer.run()
        if counters.sim_steps < budget:  # stopped by a signal: it checkpointed
            raise SystemExit(f"{run_dir}: interrupted at {counters.sim_steps:,}; rerun to go on")
        reached = counters.sim_steps
        done.append(json.dumps(reading(run_dir, name)))
        atomic_write_bytes(record, ("\n".join(done) + "\n").encode())
        print(done[-1], flush=True)


def reading(run_dir: Path, name: str) -> dict:
    """The policy's std and the training's last scores at a run's checkpoint."""
    from prhea import checkpoint

    header, arrays = checkpoint.load(run_dir)
    rows = csv.DictReader(io.StringIO((run_dir / "progress.csv").read_text()))
    scores = [float(row["score"]) for row in rows]
    return {
        "name": name,
        "sim_steps": int(header["counters"]["sim_steps"]),
        "executed_steps": int(header["counters"]["executed_steps"]),
        "policy_std": [round(float(s), 3) for s in np.exp(arrays["params/policy/log_std"])],
        "last_scores": [round(s, 1) for s in scores[-3:]],
    }


def write_doc(args: argparse.Namespace, rows: list[dict]) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from docsection import write_section

    command = shlex.join(["benchmarks/policy_spread.py", *sys.argv[1:]])
    lines = [
        f"Command: `.venv/bin/python {command}`.",
        "",
        "| run | simulator steps | executed steps | policy std (min-max) | last 3 training scores"
        " |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        std = row["policy_std"]
        scores = ", ".join(f"{s:.0f}" for s in row["last_scores"])
        lines.append(
            f"| {row['name']} | {row['sim_steps']:,} | {row['executed_steps']:,} | "
            f"{min(std):.2f}-{max(std):.2f} | {scores} |"
        )
    write_section("POLICY_SPREAD", lines)


if __name__ == "__main__":
    main()
