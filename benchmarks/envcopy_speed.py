"""The env-copy backend's speed on a task of one's own, against the env's own step loop.

    .venv/bin/python benchmarks/envcopy_speed.py --code old=/tmp/old/src new=src \
        --checkpoint /tmp/swingrun --rounds 3 --section

Runs `prhea bench swing_task:Swing-v0 --json` (examples/swing_task.py, which only env-copy
can plan on) with each code on PYTHONPATH in turn, round after round, in RHEA mode and, with
--checkpoint (a `prhea train swing_task:Swing-v0` run), in p-RHEA mode, whose generation 1
steps the env copies one step per call. Prints, per code and mode, the medians over the
rounds of the planner's steps/s and of its ratio to the Gymnasium step loop that the same
bench measures on the same states.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from docsection import write_section

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "swing_task:Swing-v0"


def bench(code: str, extra: list[str], states: int) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([code, str(ROOT / "examples")])}
    command = [sys.executable, "-m", "prhea.cli", "bench", ENV_ID, "--json", "--no-progress"]
    result = subprocess.run(
        [*command, "--states", str(states), *extra],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if result.returncode != 0:
        raise SystemExit(f"bench with {code} failed: {result.stderr.strip().splitlines()[-1]}")
    return json.loads(result.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--code", nargs="+", required=True, metavar="NAME=SRC", help="source trees to compare"
    )
    parser.add_argument("--checkpoint", help="a Swing-v0 training run, for the p-RHEA mode")
    parser.add_argument("--rounds", type=int, default=3, help="benches per code and mode")
    parser.add_argument("--states", type=int, default=5, help="episode states per bench")
    parser.add_argument("--section", action="store_true", help="write docs/benchmarks.md")
    args = parser.parse_args()
    codes = dict(item.split("=", 1) for item in args.code)
    modes = {"rhea": []}
    if args.checkpoint:
        modes["prhea"] = ["--checkpoint", args.checkpoint]
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.rounds):
        for mode, extra in modes.items():
            for name, src in codes.items():
                runs.setdefault((mode, name), []).append(bench(src, extra, args.states))
    command = " ".join(["benchmarks/envcopy_speed.py", *sys.argv[1:]])
    lines = [
        f"Command: `.venv/bin/python {command}`. Medians over {args.rounds} rounds, the codes "
        "alternating within each round.",
        "",
        "| mode | code | planner steps/s | Gymnasium loop steps/s | planner / Gymnasium loop |",
        "|---|---|---|---|---|",
    ]
    for (mode, name), results in runs.items():
        planner = statistics.median(r["planner_steps_per_s"] for r in results)
        loop = statistics.median(r["gym_loop_steps_per_s"] for r in results)
        ratio = statistics.median(r["planner_vs_gym_loop"] for r in results)
        lines.append(f"| {mode} | {name} | {planner:,.0f} | {loop:,.0f} | {ratio:.2f} |")
    print("\n".join(lines))
    if args.section:
        write_section("ENVCOPY_SPEED", lines)


if __name__ == "__main__":
    main()
