"""Run `prhea bench` on the paper's 8 tasks and write the table into docs/benchmarks.md.

    .venv/bin/python benchmarks/throughput.py [--states 10] [--tasks Hopper-v5 ...]

Each task is one `prhea bench ENV --json` process, so the three throughputs of a row are
measured side by side in the same run. The section between the THROUGHPUT markers of
docs/benchmarks.md is replaced; the rest of the file is kept.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from docsection import write_section

from prhea.sim.tasks import PAPER_TASKS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=10, help="episode states per task")
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS), help="env ids")
    args = parser.parse_args()
    rows = []
    for env_id in args.tasks:
        command = [sys.executable, "-m", "prhea.cli", "bench", env_id, "--json"]
        command += ["--states", str(args.states)]
        out = subprocess.run(command, capture_output=True, text=True, check=True).stdout
        rows.append(json.loads(out))
        print(rows[-1], file=sys.stderr)
    lines = [
        f"Command: `.venv/bin/python benchmarks/throughput.py --states {args.states}` "
        "(each row is one `prhea bench ENV --json` run).",
        "",
        "| task | threads | NP | planner steps/s | raw MuJoCo steps/s | Gymnasium loop steps/s "
        "| planner / raw | planner / Gym loop | raw / Gym loop | planner time in simulation |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['threads']} | {r['population_size']} "
            f"| {r['planner_steps_per_s']:.0f} | {r['raw_mujoco_steps_per_s']:.0f} "
            f"| {r['gym_loop_steps_per_s']:.0f} | {r['planner_vs_raw']:.3f} "
            f"| {r['planner_vs_gym_loop']:.2f} | {r['raw_vs_gym_loop']:.2f} "
            f"| {r['planner_time_in_simulation']:.1%} |"
        )
    write_section("THROUGHPUT", lines)


if __name__ == "__main__":
    main()
