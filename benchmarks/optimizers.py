"""Every optimiser's cost per generation, and `prhea bench --optimizer X` on Hopper and
Humanoid, written into docs/benchmarks.md (the OPTIMIZERS section).

    .venv/bin/python benchmarks/optimizers.py [--states 10] [--tasks Hopper-v5 Humanoid-v5]
        [--variants cmaes pycma icem mppi ps icem-knots] [--record benchmarks/optimizers.jsonl]

The cost per generation is one ask + tell in numpy, a fresh state every 20 generations (a
planning cycle), at this problem's sizes (NP 16, D 60: Hopper; NP 21, D 340: Humanoid, both
H = 20), on one BLAS thread as the planner runs them. Each bench row is one
`prhea bench ENV --json --optimizer X` process: planner and raw MuJoCo side by side in the
same run, on the states of an episode played with that optimiser. The section between the
OPTIMIZERS markers of docs/benchmarks.md is replaced; the rest of the file is kept. Every
bench row is also appended to `--record` (JSON lines), and the table shows, for each task
and variant, the medians over all its rows there (and the range of planner / raw), so that
rows can be measured one at a time and repeated (on a shared machine: each when nothing
else runs).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from docsection import write_section
from threadpoolctl import threadpool_limits

from prhea.optim import OPTIMIZERS, Problem, make_optimizer

VARIANTS = {name: [name] for name in OPTIMIZERS} | {
    "icem-knots": ["icem", "--knots", "4", "--interpolation", "cubic"]
}
RECORD = Path(__file__).resolve().parent / "optimizers.jsonl"


def generation_cost(name: str, population: int, dim: int, cycles: int = 10) -> float:
    """Median seconds per generation (ask + tell) over `cycles` cycles of 20 generations."""
    rng = np.random.default_rng(0)
    problem = Problem(-np.ones(dim), np.ones(dim), population, 20, generations=20)
    times = []
    for _ in range(cycles + 1):  # the first is a warm-up
        optimizer = make_optimizer(name)
        t0 = time.perf_counter()
        state = optimizer.init(problem, {})
        for _ in range(20):
            x, state = optimizer.ask(state, rng)
            state = optimizer.tell(state, x, -np.sum(x**2, axis=1))
        times.append((time.perf_counter() - t0) / 20)
    return float(np.median(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--states", type=int, default=10, help="episode states per bench run")
    parser.add_argument(
        "--tasks", nargs="+", default=["Hopper-v5", "Humanoid-v5"], help="env ids to bench"
    )
    parser.add_argument(
        "--variants",
        nargs="*",
        default=list(VARIANTS),
        choices=list(VARIANTS),
        help="bench rows to measure (none: only the costs, and the table from --record)",
    )
    parser.add_argument("--record", type=Path, default=RECORD, help="JSON lines of bench rows")
    args = parser.parse_args()
    warnings.simplefilter("ignore")  # pycma's InjectionWarning
    with threadpool_limits(1, user_api="blas"):
        costs = {
            name: (generation_cost(name, 16, 60), generation_cost(name, 21, 340))
            for name in OPTIMIZERS
        }
    for env_id in args.tasks:
        for variant in args.variants:
            command = [sys.executable, "-W", "ignore", "-m", "prhea.cli", "bench", env_id]
            command += ["--json", "--states", str(args.states), "--optimizer", *VARIANTS[variant]]
            out = subprocess.run(command, capture_output=True, text=True, check=True).stdout
            row = {**json.loads(out), "variant": " ".join(VARIANTS[variant]), "date": time.ctime()}
            with args.record.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(row, file=sys.stderr)
    runs: dict[tuple[str, str], list[dict]] = {}
    for line in args.record.read_text().splitlines():
        row = json.loads(line)
        runs.setdefault((row["env"], row["variant"]), []).append(row)
    lines = [
        f"Command: `.venv/bin/python benchmarks/optimizers.py --states {args.states}` (each "
        "bench row is one `prhea bench ENV --json --optimizer X` run, recorded in "
        "benchmarks/optimizers.jsonl).",
        "",
        "Cost of one generation (ask + tell, numpy, one BLAS thread):",
        "",
        "| optimizer | NP 16, D 60 (Hopper) | NP 21, D 340 (Humanoid) |",
        "|---|---|---|",
        *(
            f"| {name} | {small * 1e3:.3f} ms | {large * 1e3:.3f} ms |"
            for name, (small, large) in costs.items()
        ),
        "",
        "Throughput, medians over the runs (planner / raw: median, and range over the runs):",
        "",
        "| task | optimizer | NP | runs | planner steps/s | raw MuJoCo steps/s | planner / raw "
        "| planner time in simulation |",
        "|---|---|---|---|---|---|---|---|",
        *(_row(env, variant, rows) for (env, variant), rows in sorted(runs.items())),
    ]
    write_section("OPTIMIZERS", lines)


def _row(env: str, variant: str, rows: list[dict]) -> str:
    def median(key: str) -> float:
        return float(np.median([r[key] for r in rows]))

    ratios = [r["planner_vs_raw"] for r in rows]
    return (
        f"| {env} | {variant} | {rows[0]['population_size']} | {len(rows)} "
        f"| {median('planner_steps_per_s'):.0f} | {median('raw_mujoco_steps_per_s'):.0f} "
        f"| {median('planner_vs_raw'):.3f} ({min(ratios):.3f}-{max(ratios):.3f}) "
        f"| {median('planner_time_in_simulation'):.1%} |"
    )


if __name__ == "__main__":
    main()
