"""Per-generation cost of ask + tell, prhea's CMA-ES against pycma, in a planner's pattern.

    .venv/bin/python benchmarks/cmaes_cost.py

A fresh optimiser per cycle of 20 generations (construction included), D = 60 (Hopper,
H = 20) and D = 340 (Humanoid, H = 20); both timed in the same process, interleaved.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from prhea.optim import CMAES, Problem, PyCMA, paper_population_size


def cycle(cls, dim: int, rng: np.random.Generator) -> float:
    t0 = time.perf_counter()
    es = cls()
    state = es.init(Problem(-np.ones(dim), np.ones(dim), paper_population_size(dim)), {})
    for _ in range(20):
        x, state = es.ask(state, rng)
        state = es.tell(state, x, -np.sum(x**2, axis=1))
    return (time.perf_counter() - t0) / 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args()  # no options: D = 60 and 340, 10 timed cycles of 20 generations each
    threadpool_limits(1, user_api="blas")  # as the planner runs them
    rng = np.random.default_rng(0)
    for dim in (60, 340):
        for cls in (CMAES, PyCMA):
            cycle(cls, dim, rng)  # warm-up
        times = {CMAES: [], PyCMA: []}
        for _ in range(10):
            for cls in (CMAES, PyCMA):
                times[cls].append(cycle(cls, dim, rng))
        ours, theirs = np.median(times[CMAES]), np.median(times[PyCMA])
        print(
            f"D={dim}: prhea CMAES {ours * 1e3:.3f} ms/generation, pycma {theirs * 1e3:.3f} "
            f"ms/generation, ratio {theirs / ours:.1f}x"
        )


if __name__ == "__main__":
    main()
