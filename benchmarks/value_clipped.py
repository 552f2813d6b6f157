"""p-RHEA with its value read only inside the range of its training states (issue #11).

    .venv/bin/python benchmarks/value_clipped.py HalfCheetah-v5
        experiments/paper-lite/HalfCheetah-v5/prhea-h20/seed2/train [--percentile 0.5]
        [--clip obs|value]

Plays one episode (seed 100, NG = 5, one thread) as `prhea play ENV --algo prhea
--checkpoint RUN` does, except that the value is kept within what its training saw. With
`--clip obs` (the default) each observation is clipped, per dimension, to the [p, 100 - p]
percentiles of the run's replay buffer before the value reads it: V then never
extrapolates past the states it was fitted on. With `--clip value` V's output is clipped
to the [p, 100 - p] percentiles of the buffer's value targets: V may read any state, but
never rates one beyond the values it was fitted to. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from prhea.checkpoint import load
from prhea.config import PlannerConfig
from prhea.evaluate import PlannerAgent
from prhea.planner import Planner
from prhea.prior import LearnedPrior


class ClippedValuePrior(LearnedPrior):
    """A prior whose value reads observations clipped to [low, high]."""

    def __init__(self, params, rng, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__(params, rng)
        self.low, self.high = low, high

    def value(self, obs: np.ndarray) -> np.ndarray | None:
        return self.nets.value(np.clip(obs, self.low, self.high))


class BoundedValuePrior(LearnedPrior):
    """A prior whose value's output is clipped to [low, high]."""

    def __init__(self, params, rng, low: float, high: float) -> None:
        super().__init__(params, rng)
        self.low, self.high = low, high

    def value(self, obs: np.ndarray) -> np.ndarray | None:
        return np.clip(self.nets.value(obs), self.low, self.high)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id")
    parser.add_argument("run", type=Path, help="a training run directory (its buffer is read)")
    parser.add_argument("--percentile", type=float, default=0.5, help="p of [p, 100 - p]")
    parser.add_argument("--seed", type=int, default=100, help="episode seed")
    parser.add_argument("--generations", type=int, default=5, help="NG")
    parser.add_argument(
        "--clip", choices=["obs", "value"], default="obs", help="what is kept in range"
    )
    args = parser.parse_args()
    _, arrays = load(args.run)
    size = int(arrays["buffer/size"])
    kept = arrays["buffer/obs"][:size] if args.clip == "obs" else arrays["buffer/returns"][:size]
    low = np.percentile(kept, args.percentile, axis=0)
    high = np.percentile(kept, 100 - args.percentile, axis=0)
    kind = ClippedValuePrior if args.clip == "obs" else BoundedValuePrior

    class Agent(PlannerAgent):
        def planner(self, rng: np.random.Generator) -> Planner:
            return Planner(self.model, self.config, rng, kind(self.params, rng, low, high))

    config = PlannerConfig(generations=args.generations)
    with Agent(args.env_id, config, args.run, threads=1) as agent:
        started = time.perf_counter()
        episode = agent.play(args.seed)
    print(
        json.dumps(
            {
                "env": args.env_id,
                "run": str(args.run),
                "clip": args.clip,
                "percentile": args.percentile,
                "seed": args.seed,
                "generations": args.generations,
                "return": float(episode.rewards.sum()),
                "length": len(episode.rewards),
                "wall_s": round(time.perf_counter() - started, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
