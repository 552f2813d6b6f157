"""kill -9 a training run midway, resume it, and check what survived.

    .venv/bin/python benchmarks/kill_resume.py [--env InvertedDoublePendulum-v5]
        [--budget 600000] [--checkpoint-every 50] [--kill-after 40]

Checks: the resumed run reaches its budget; progress.csv has one well-formed row per
episode, numbered 1..N without duplicates; the work lost to the kill is at most one
checkpoint interval (in cycles). Prints one JSON line with the figures.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from prhea import checkpoint


def counters(run: Path) -> dict:
    header, _ = checkpoint.load(run)
    return header["counters"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="InvertedDoublePendulum-v5", help="task to train")
    parser.add_argument("--budget", type=int, default=600_000, help="simulator steps of the run")
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=50,
        metavar="CYCLES",
        help="the run's checkpoint interval (`prhea train --checkpoint-every`)",
    )
    parser.add_argument(
        "--kill-after",
        type=float,
        default=40.0,
        help="seconds of training after the first checkpoint before the kill -9",
    )
    args = parser.parse_args()
    from prhea.train import PROGRESS_COLUMNS  # imports JAX: after parsing, not for --help

    run = Path(tempfile.mkdtemp()) / "run"
    command = [sys.executable, "-m", "prhea.cli", "train", args.env, "--budget", str(args.budget)]
    command += ["--checkpoint-every", str(args.checkpoint_every), "--no-progress"]
    process = subprocess.Popen([*command, "--out", str(run)], stderr=subprocess.DEVNULL)
    while not (run / "checkpoint.npz").exists():
        time.sleep(0.1)
    time.sleep(args.kill_after)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    # cycles done at the kill: the checkpoint's plus what progress.csv saw after it
    saved = counters(run)
    with open(run / "progress.csv") as f:
        on_disk = [line for line in f.read().splitlines()[1:] if line]
    last_sim_steps = max([int(line.split(",")[0]) for line in on_disk] or [0])
    per_cycle = saved["sim_steps"] / max(saved["cycles"], 1)
    resumed = subprocess.run(
        [sys.executable, "-m", "prhea.cli", "train", "--resume", str(run), "--no-progress"],
        stderr=subprocess.PIPE,
        text=True,
    )
    final = counters(run)
    with open(run / "progress.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    episodes = [int(r[PROGRESS_COLUMNS.index("episode")]) for r in rows]
    report = {
        "env": args.env,
        "budget": args.budget,
        "checkpoint_every_cycles": args.checkpoint_every,
        "killed_after_s": args.kill_after,
        "checkpoint_cycles_at_kill": saved["cycles"],
        "checkpoint_sim_steps_at_kill": saved["sim_steps"],
        "rows_on_disk_at_kill": len(on_disk),
        "rows_kept_by_checkpoint": saved["episodes"],
        # work seen on disk past the checkpoint (a lower bound of what the kill lost)
        "lost_sim_steps_seen": max(0, last_sim_steps - saved["sim_steps"]),
        "interval_sim_steps": round(per_cycle * args.checkpoint_every),
        "resume_exit_code": resumed.returncode,
        "final_sim_steps": final["sim_steps"],
        "reached_budget": final["sim_steps"] >= args.budget,
        "rows": len(rows),
        "episodes_numbered_1_to_n": episodes == list(range(1, len(rows) + 1)),
        "rows_well_formed": header == list(PROGRESS_COLUMNS)
        and all(len(r) == len(PROGRESS_COLUMNS) for r in rows),
    }
    report["lost_at_most_one_interval"] = (
        report["lost_sim_steps_seen"] <= report["interval_sim_steps"]
    )
    print(json.dumps(report))
    ok = (
        resumed.returncode == 0
        and report["reached_budget"]
        and report["episodes_numbered_1_to_n"]
        and report["rows_well_formed"]
        and report["lost_at_most_one_interval"]
    )
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
