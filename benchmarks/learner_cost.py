"""Cost of one cycle's learning (NT = 50 updates of 32), JAX's lax.scan against the C step.

    .venv/bin/python benchmarks/learner_cost.py [--shapes 11x3 376x17] [--repeats 30]

For each (obs_dim x action_dim), the learners start from the same parameters and are timed
interleaved in one process on the same minibatches: JAX, the native step on 2 threads, and
on 1 thread. Prints the median milliseconds per cycle and the ratios.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--shapes",
        nargs="+",
        default=["11x3", "376x17"],
        metavar="OBSxACTION",
        help="network shapes to time, each as obs_dim x action_dim",
    )
    parser.add_argument("--repeats", type=int, default=30, help="timed cycles per learner")
    args = parser.parse_args()
    import jax  # imported after parsing: not for --help

    from prhea import kernel as native_library
    from prhea.learner import JaxLearner, NativeLearner
    from prhea.nets import LearnConfig, init_params

    kernel = native_library.load()
    if kernel is None:
        raise SystemExit("learner_cost: the native kernel is not built")
    config = LearnConfig()
    for shape in args.shapes:
        obs_dim, action_dim = (int(x) for x in shape.split("x"))
        params = init_params(jax.random.key(0), obs_dim, action_dim)
        params = {k: np.asarray(v) for k, v in params.items()}
        rng = np.random.default_rng(0)
        batches = (
            rng.standard_normal((50, 32, obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, (50, 32, action_dim)).astype(np.float32),
            rng.standard_normal((50, 32)).astype(np.float32),
        )
        learners = {
            "jax": JaxLearner(params, config),
            "native, 2 threads": NativeLearner(params, config, kernel, threads=2),
            "native, 1 thread": NativeLearner(params, config, kernel, threads=1),
        }
        times: dict[str, list[float]] = {name: [] for name in learners}
        for learner in learners.values():
            learner.update(*batches)  # compile, warm up
        for _ in range(args.repeats):
            for name, learner in learners.items():
                started = time.perf_counter()
                learner.update(*batches)
                times[name].append(time.perf_counter() - started)
        medians = {name: 1000 * float(np.median(t)) for name, t in times.items()}
        line = ", ".join(f"{name} {ms:.2f} ms" for name, ms in medians.items())
        speedup = medians["jax"] / medians["native, 2 threads"]
        print(
            f"obs {obs_dim} x action {action_dim}: {line}; jax / native (2 threads) {speedup:.2f}"
        )


if __name__ == "__main__":
    main()
