"""evosax's cost per generation against prhea's numpy optimisers, at this problem's sizes
(issue #11: measure evosax before depending on it). Written into docs/benchmarks.md (the
EVOSAX_COST section).

    .venv/bin/python benchmarks/evosax_cost.py --evosax-python PYTHON [--cycles 10]

evosax needs flax, which prhea does not install, so it runs in an interpreter of its own
(PYTHON: a virtual environment with evosax and the same jax, e.g. `python3.11 -m venv
/tmp/evx && /tmp/evx/bin/pip install jax==X jaxlib==X evosax`); this script starts it with
`--evosax-only` and reads its timings as JSON. Both sides time what a planner pays per
generation: ask, then tell with a fitness computed in numpy (as the simulator's is), a fresh
state every 20 generations (a planning cycle), numpy on one BLAS thread and XLA with its
multi-threaded Eigen off. evosax's ask and tell are
jitted (compiled before timing) and their results are copied to numpy, which is what a
planner that simulates the rows needs. Medians over `--cycles` cycles.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

# the BLAS on one thread, as the planner's optimiser runs, and XLA's multi-threaded Eigen off,
# set before either loads
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

SIZES = [(16, 60, "Hopper"), (21, 340, "Humanoid")]  # NP, D (H = 20), the task it is
EVOSAX = ["CMA_ES", "Sep_CMA_ES", "SimpleES"]  # evosax's nearest to cmaes and icem


def evosax_costs(cycles: int) -> dict[str, dict[str, float]]:
    """{evosax strategy: {"NP,D": median seconds per generation}}; needs evosax."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from evosax import algorithms

    out: dict[str, dict[str, float]] = {}
    for name in EVOSAX:
        out[name] = {}
        for population, dim, _ in SIZES:
            es = getattr(algorithms, name)(population_size=population, solution=jnp.zeros(dim))
            params = es.default_params
            init, ask, tell = jax.jit(es.init), jax.jit(es.ask), jax.jit(es.tell)
            key = jax.random.key(0)
            times = []
            for _ in range(cycles + 1):  # the first compiles and warms up
                t0 = time.perf_counter()
                key, k = jax.random.split(key)
                state = init(k, jnp.zeros(dim), params)
                for _ in range(20):
                    key, k_ask, k_tell = jax.random.split(key, 3)
                    x, state = ask(k_ask, state, params)
                    rows = np.asarray(x)  # to the simulator
                    fitness = np.sum(rows**2, axis=1)  # evosax minimises
                    state, _ = tell(k_tell, x, jnp.asarray(fitness), state, params)
                jax.block_until_ready(state)
                times.append((time.perf_counter() - t0) / 20)
            out[name][f"{population},{dim}"] = float(np.median(times[1:]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--evosax-python", help="an interpreter with evosax installed")
    parser.add_argument("--cycles", type=int, default=10, help="timed cycles of 20 generations")
    parser.add_argument(
        "--evosax-only", action="store_true", help="print evosax's timings as JSON (internal)"
    )
    args = parser.parse_args()
    if args.evosax_only:
        print(json.dumps(evosax_costs(args.cycles)))
        return
    if not args.evosax_python:
        parser.error("--evosax-python is required (an interpreter with evosax installed)")

    from docsection import write_section
    from optimizers import generation_cost
    from threadpoolctl import threadpool_limits

    script = str(Path(__file__).resolve())
    child = [args.evosax_python, script, "--evosax-only", "--cycles", str(args.cycles)]
    result = subprocess.run(child, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        sys.exit(f"evosax_cost.py: {args.evosax_python} failed: {result.stderr.strip()[-400:]}")
    evosax = json.loads(result.stdout.strip().splitlines()[-1])
    version = subprocess.run(
        [
            args.evosax_python,
            "-c",
            "from importlib.metadata import version as v; print(v('evosax'), v('jax'))",
        ],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.split()
    with threadpool_limits(1, user_api="blas"):
        ours = {
            name: {f"{p},{d}": generation_cost(name, p, d, args.cycles) for p, d, _ in SIZES}
            for name in ("cmaes", "icem", "pycma")
        }
    head = " | ".join(f"NP {p}, D {d} ({task})" for p, d, task in SIZES)
    lines = [
        "Command: `.venv/bin/python benchmarks/evosax_cost.py --evosax-python "
        f"{args.evosax_python} --cycles {args.cycles}` (evosax {version[0] if version else '?'}"
        f", jax {version[1] if len(version) > 1 else '?'}).",
        "",
        "Milliseconds per generation (ask + tell, a fresh state every 20 generations; numpy "
        "on one BLAS thread, evosax jitted with XLA's multi-threaded Eigen off, its rows "
        "copied to numpy and the fitness back):",
        "",
        f"| optimizer | {head} |",
        "|---|" + "---|" * len(SIZES),
    ]
    for label, costs in [
        *((f"prhea {k}", v) for k, v in ours.items()),
        *((f"evosax {k}", v) for k, v in evosax.items()),
    ]:
        cells = " | ".join(f"{costs[f'{p},{d}'] * 1e3:.3f}" for p, d, _ in SIZES)
        lines.append(f"| {label} | {cells} |")
    ratio = [evosax["CMA_ES"][f"{p},{d}"] / ours["cmaes"][f"{p},{d}"] for p, d, _ in SIZES]
    lines += [
        "",
        "evosax CMA_ES / prhea cmaes: "
        + ", ".join(f"{r:.2f} at NP {p}, D {d}" for r, (p, d, _) in zip(ratio, SIZES, strict=True))
        + ".",
    ]
    write_section("EVOSAX_COST", lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
