"""What p-RHEA's generation 1 (the policy's rollouts in the kernel) costs against a random
generation, per generation and per simulator step.

    .venv/bin/python benchmarks/policy_generation.py [--envs InvertedPendulum-v5 Hopper-v5]
        [--steps 200] [--section]

Per task, one episode of `--steps` executed steps with the shipped prior (`pretrained`;
Humanoid has none yet; H = 20, NG = 5, seed 100, one thread): every kernel call of a
generation is timed in CPU time of the calling thread (with one thread the kernel runs on
it), and the steps it simulated are counted (each sequence stops at its first terminal
state). Calls of one sequence (generation 1's warm start) are left out. Generation 1 runs the policy
network per step inside the kernel; generations 2-5 replay CMA-ES's sequences. CPU time,
not wall time, so that other processes on the machine count less. `--section` writes the
table into docs/benchmarks.md (POLICY_GENERATION).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np

from prhea.config import PlannerConfig
from prhea.evaluate import PlannerAgent
from prhea.sim.native import NativeModel


def measure(env_id: str, steps: int) -> dict[str, tuple[float, int, int]]:
    """{"policy" | "random": (CPU seconds, kernel calls, simulated steps)}."""
    totals = {"policy": [0.0, 0, 0], "random": [0.0, 0, 0]}
    run = NativeModel._kernel_run

    def timed(self, states, control, policy):
        started = time.thread_time()
        out = run(self, states, control, policy)
        elapsed = time.thread_time() - started
        if policy is None and len(control) == 1:
            return out  # one sequence: not a generation
        entry = totals["random" if policy is None else "policy"]
        entry[0] += elapsed
        entry[1] += 1
        # the record's rows after a sequence's early stop stay zero, time included
        entry[2] += int(np.count_nonzero(out[1]["time"]))
        return out

    NativeModel._kernel_run = timed
    try:
        config = PlannerConfig(horizon=20, generations=5)  # p-RHEA at play, the paper's
        with PlannerAgent(env_id, config, "pretrained", threads=1) as agent:
            if not isinstance(agent.model, NativeModel):
                sys.exit(f"{env_id}: the native kernel is not in use")
            agent.play(100, max_steps=steps)
    finally:
        NativeModel._kernel_run = run
    return {k: (v[0], v[1], v[2]) for k, v in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--envs", nargs="+", default=["InvertedPendulum-v5", "Hopper-v5"], help="env ids"
    )
    parser.add_argument("--steps", type=int, default=200, help="executed steps per task")
    parser.add_argument(
        "--section", action="store_true", help="write the table into docs/benchmarks.md"
    )
    args = parser.parse_args()
    lines = [
        f"Command: `.venv/bin/python benchmarks/policy_generation.py {shlex.join(sys.argv[1:])}`.",
        "",
        "| task | generation | calls | simulated steps per generation | CPU ms per generation "
        "| CPU us per simulated step |",
        "|---|---|---|---|---|---|",
    ]
    for env_id in args.envs:
        totals = measure(env_id, args.steps)
        for kind, label in (("policy", "1 (policy)"), ("random", "2-5 (CMA-ES)")):
            seconds, calls, steps = totals[kind]
            lines.append(
                f"| {env_id} | {label} | {calls} | {steps / calls:.0f} | "
                f"{seconds / calls * 1e3:.2f} | {seconds / steps * 1e6:.1f} |"
            )
    print("\n".join(lines))
    if args.section:
        from docsection import write_section

        write_section("POLICY_GENERATION", lines)


if __name__ == "__main__":
    main()
