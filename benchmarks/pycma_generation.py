"""pycma's cost per generation through prhea's `PyCMA` (ask + tell, one BLAS thread), as a
planning cycle runs it: a fresh ES per cycle of 20 generations, the box clipping the asked
solutions. To compare two versions of prhea, run it under each, alternating:

    PYTHONPATH=/tmp/old/src .venv/bin/python benchmarks/pycma_generation.py
    .venv/bin/python benchmarks/pycma_generation.py

It prints the median over `--cycles` cycles of the milliseconds per generation, for Hopper's
size (NP 16, D 60) and Humanoid's (NP 21, D 340) at H = 20.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

import prhea
from prhea.optim import Problem, PyCMA

SIZES = {"Hopper": (16, 60), "Humanoid": (21, 340)}


def per_generation(population: int, dim: int, cycles: int) -> float:
    """Median seconds per generation over `cycles` cycles of 20 generations."""
    problem = Problem(-np.ones(dim), np.ones(dim), population)
    optimizer, rng = PyCMA(), np.random.default_rng(0)
    optimizer.init(problem)  # the template ES, made once per size as the planner does
    times = []
    for _ in range(cycles):
        started = time.perf_counter()
        state = optimizer.init(problem)
        for _ in range(20):
            x, state = optimizer.ask(state, rng)
            state = optimizer.tell(state, x, -np.sum((x - 0.3) ** 2, axis=1))
        times.append((time.perf_counter() - started) / 20)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=30, help="cycles of 20 generations")
    args = parser.parse_args()
    with threadpool_limits(1, user_api="blas"):
        costs = {k: per_generation(*size, args.cycles) for k, size in SIZES.items()}
    shown = ", ".join(f"{k} {v * 1e3:.3f} ms" for k, v in costs.items())
    print(f"{prhea.__file__}: {shown} per generation")


if __name__ == "__main__":
    main()
