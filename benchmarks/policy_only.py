"""p-RHEA's policy prior without its value: how far does the policy's first generation
alone carry RHEA? (issue #11's goal)

Plays `prhea play ENV --algo prhea --checkpoint CHECKPOINT` as prhea does, except that
V(s_L) never enters the fitness (the prior's `value_active` is off): generation 1 is the
policy's NP rollouts and CMA-ES then optimises the H-step return alone, as RHEA does.

    .venv/bin/python benchmarks/policy_only.py HalfCheetah-v5 --generations 20 --seeds 100
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from prhea.config import PlannerConfig
from prhea.evaluate import PlannerAgent
from prhea.planner import Planner
from prhea.prior import LearnedPrior


class PolicyOnlyAgent(PlannerAgent):
    """A p-RHEA agent whose planner never adds V(s_L) to a sequence's fitness."""

    def planner(self, rng: np.random.Generator) -> Planner:
        prior = LearnedPrior(self.params, rng, value_active=lambda: False)
        return Planner(self.model, self.config, rng, prior)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", help="Gymnasium id, e.g. HalfCheetah-v5")
    parser.add_argument("--checkpoint", default="pretrained", help="run, .npz or pretrained")
    parser.add_argument("--horizon", type=int, default=20, help="H (default: 20)")
    parser.add_argument("--generations", type=int, default=5, help="NG (default: 5)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100], help="episode seeds")
    parser.add_argument("--threads", type=int, default=1, help="simulation threads")
    args = parser.parse_args()
    config = PlannerConfig(horizon=args.horizon, generations=args.generations)
    agent = PolicyOnlyAgent(args.env_id, config, args.checkpoint, threads=args.threads)
    try:
        for seed in args.seeds:
            started = time.perf_counter()
            episode = agent.play(seed)
            row = {
                "env": args.env_id, "checkpoint": args.checkpoint, "value": False,
                "horizon": args.horizon, "generations": args.generations, "seed": seed,
                "return": round(episode.score, 1), "length": episode.length,
                "sim_steps": episode.sim_steps,
                "wall_s": round(time.perf_counter() - started, 1),
            }  # fmt: skip
            print(json.dumps(row), flush=True)
    finally:
        agent.close()


if __name__ == "__main__":
    main()
