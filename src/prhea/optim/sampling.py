"""Predictive sampling, MuJoCo MPC's simplest planner.

A nominal sequence plus NP Gaussian perturbations of it, clip(nominal + sigma eps), with a
fixed std sigma = `sigma_scale` x each action's range; the best of the nominal and the
samples becomes the nominal. The nominal itself is evaluated once per cycle (generation 1,
row 0); after that every row is a perturbation. Between cycles the nominal is shifted by the
executed steps (`carry`), as MuJoCo MPC resamples its nominal policy at the new time.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from prhea.optim.base import Box, Carry, Problem, positive, with_injected


@dataclass(frozen=True)
class PredictiveSamplingConfig:
    sigma_scale: float = field(
        default=0.3, metadata={"help": "perturbation std, a fraction of each action's range"}
    )

    def __post_init__(self) -> None:
        positive("sigma scale", self.sigma_scale)


@dataclass(frozen=True)
class PredictiveSamplingState:
    box: Box
    problem: Problem
    nominal: np.ndarray
    """In unit coordinates."""
    nominal_fitness: float = -math.inf
    evaluated: bool = False


class PredictiveSampling:
    name = "ps"
    Config = PredictiveSamplingConfig

    def __init__(self, config: PredictiveSamplingConfig | None = None) -> None:
        self.config = config or PredictiveSamplingConfig()

    def init(self, problem: Problem, carry: Carry | None = None) -> PredictiveSamplingState:
        box = Box(problem)
        nominal = box.carried(carry, "nominal")
        return PredictiveSamplingState(box, problem, nominal)

    def ask(
        self,
        state: PredictiveSamplingState,
        rng: np.random.Generator,
        injected: np.ndarray | None = None,
    ) -> tuple[np.ndarray, PredictiveSamplingState]:
        eps = rng.standard_normal((state.problem.population_size, state.problem.dim))
        x = state.box.from_unit(state.nominal + 2 * self.config.sigma_scale * eps)
        if not state.evaluated:
            x[0] = state.box.from_unit(state.nominal)
        return with_injected(x, injected), state

    def tell(
        self,
        state: PredictiveSamplingState,
        solutions: np.ndarray,
        fitness: np.ndarray,
        asked: bool = True,
    ) -> PredictiveSamplingState:
        fitness = np.where(np.isnan(fitness), -np.inf, np.asarray(fitness, dtype=np.float64))
        i = int(np.argmax(fitness))
        if fitness[i] > state.nominal_fitness:
            nominal = state.box.to_unit(np.asarray(solutions[i], dtype=np.float64))
            return dataclasses.replace(
                state, nominal=nominal, nominal_fitness=float(fitness[i]), evaluated=True
            )
        return dataclasses.replace(state, evaluated=True)

    def carry(self, state: PredictiveSamplingState) -> Carry:
        return {"nominal": state.box.from_unit(state.nominal)}

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        return 8 * (4 * population_size * dim + 4 * dim)
