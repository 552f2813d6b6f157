"""Every optimiser's cost per generation, and `prhea bench --optimizer X` on Hopper and
Humanoid, written into docs/benchmarks.md (the OPTIMIZERS section).

    .venv/bin/python benchmarks/optimizers.py [--states 10] [--tasks Hopper-v5 Humanoid-v5]

The cost per generation is one ask + tell in numpy, a fresh state every 20 generations (a
planning cycle), at this problem's sizes (NP 16, D 60: Hopper; NP 21, D 340: Humanoid, both
H = 20), on one BLAS thread as the planner runs them. Each bench row is one
`prhea bench ENV --json --optimizer X` process: planner and raw MuJoCo side by side in the
same run, on the states of an episode played with that optimiser. The section between the
OPTIMIZERS markers of docs/benchmarks.md is replaced; the rest of the file is kept.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings

import numpy as np
from docsection import write_section
from threadpoolctl import threadpool_limits

from prhea.optim import OPTIMIZERS, Problem, make_optimizer

VARIANTS = [[name] for name in OPTIMIZERS] + [["icem", "--knots", "4", "--interpolation", "cubic"]]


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=10, help="episode states per bench run")
    parser.add_argument("--tasks", nargs="+", default=["Hopper-v5", "Humanoid-v5"])
    args = parser.parse_args()
    warnings.simplefilter("ignore")  # pycma's InjectionWarning
    with threadpool_limits(1, user_api="blas"):
        costs = {
            name: (generation_cost(name, 16, 60), generation_cost(name, 21, 340))
            for name in OPTIMIZERS
        }
    rows = []
    for env_id in args.tasks:
        for variant in VARIANTS:
            command = [sys.executable, "-W", "ignore", "-m", "prhea.cli", "bench", env_id]
            command += ["--json", "--states", str(args.states), "--optimizer", *variant]
            out = subprocess.run(command, capture_output=True, text=True, check=True).stdout
            rows.append({**json.loads(out), "variant": " ".join(variant)})
            print(rows[-1], file=sys.stderr)
    lines = [
        f"Command: `.venv/bin/python benchmarks/optimizers.py --states {args.states}` (each "
        "bench row is one `prhea bench ENV --json --optimizer X` run; the background "
        "trainings were paused with SIGSTOP while it ran).",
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
        "| task | optimizer | NP | planner steps/s | raw MuJoCo steps/s | planner / raw "
        "| planner time in simulation |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {r['env']} | {r['variant']} | {r['population_size']} "
            f"| {r['planner_steps_per_s']:.0f} | {r['raw_mujoco_steps_per_s']:.0f} "
            f"| {r['planner_vs_raw']:.3f} | {r['planner_time_in_simulation']:.1%} |"
            for r in rows
        ),
    ]
    write_section("OPTIMIZERS", lines)


if __name__ == "__main__":
    main()
