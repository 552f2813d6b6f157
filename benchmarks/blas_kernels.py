"""What a forced OpenBLAS kernel costs the planner's own arithmetic.

    OPENBLAS_CORETYPE=SkylakeX .venv/bin/python benchmarks/blas_kernels.py
    OPENBLAS_CORETYPE=Haswell .venv/bin/python benchmarks/blas_kernels.py

On one BLAS thread, as the planner runs: a CMA-ES generation (ask + tell of prhea's own
CMA-ES) at Hopper's D = 60, NP = 16 and at Humanoid's D = 340, NP = 21, and a matrix
product of the value network's size (24 observations of 376, through 128 x 128). The
kernel OpenBLAS runs is printed first.
"""

from __future__ import annotations

import time

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from prhea.optim.base import Problem
from prhea.optim.cmaes import CMAES


def generations(problem: Problem, rng: np.random.Generator) -> None:
    """One planning cycle's 20 generations of CMA-ES on a sphere."""
    optimizer = CMAES()
    state = optimizer.init(problem)
    for _ in range(20):
        x, state = optimizer.ask(state, rng)
        state = optimizer.tell(state, x, -np.sum(x**2, 1))


def main() -> None:
    threadpool_limits(1, user_api="blas")
    kernels = sorted({i.get("architecture") for i in threadpool_info() if i["user_api"] == "blas"})
    print("OpenBLAS kernels:", ", ".join(map(str, kernels)))
    for dim, population in ((60, 16), (340, 21)):
        problem = Problem(-np.ones(dim), np.ones(dim), population, 20, 20)
        rng = np.random.default_rng(0)
        generations(problem, rng)
        started = time.perf_counter()
        for _ in range(10):
            generations(problem, rng)
        print(f"D = {dim}: {(time.perf_counter() - started) / 200 * 1e3:.3f} ms per generation")
    rng = np.random.default_rng(0)
    w1, w2, x = rng.random((376, 128)), rng.random((128, 128)), rng.random((24, 376))
    started = time.perf_counter()
    for _ in range(5000):
        (x @ w1) @ w2
    print(f"value-sized product: {(time.perf_counter() - started) / 5000 * 1e6:.1f} us")


if __name__ == "__main__":
    main()
