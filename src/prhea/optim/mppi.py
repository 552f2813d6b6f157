"""Model-predictive path integral control, MPPI (Williams et al.).

Each generation samples NP sequences around the mean, clip(mean + sigma eps), eps standard
normal, with a fixed std sigma = `sigma_scale` x each action's range, and moves the mean to
the exponentially weighted average of the samples, w_i proportional to
exp((f_i - max f) / (lambda (max f - min f))). Measuring the temperature lambda
(`temperature`) in units of the generation's fitness range makes one value fit every task's
reward scale. Between cycles the mean is shifted by the executed steps (`carry`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from prhea.optim.base import Box, Carry, Problem, positive, with_injected


@dataclass(frozen=True)
class MPPIConfig:
    sigma_scale: float = field(
        default=0.3, metadata={"help": "sampling std, a fraction of each action's range"}
    )
    temperature: float = field(
        default=0.1,
        metadata={"help": "MPPI: temperature lambda, in units of a generation's fitness range"},
    )

    def __post_init__(self) -> None:
        positive("sigma scale", self.sigma_scale)
        positive("temperature", self.temperature)


@dataclass(frozen=True)
class MPPIState:
    box: Box
    problem: Problem
    mean: np.ndarray
    """In unit coordinates."""


def softmax_weights(fitness: np.ndarray, temperature: float) -> np.ndarray | None:
    """MPPI's weights, or None where no fitness is finite."""
    fitness = np.where(np.isnan(fitness), -np.inf, np.asarray(fitness, dtype=np.float64))
    finite = np.isfinite(fitness)
    if not finite.any():
        return None
    best, worst = fitness[finite].max(), fitness[finite].min()
    spread = best - worst if best > worst else 1.0
    weights = np.where(
        finite, np.exp((np.where(finite, fitness, best) - best) / (temperature * spread)), 0.0
    )
    return weights / weights.sum()


class MPPI:
    name = "mppi"
    Config = MPPIConfig

    def __init__(self, config: MPPIConfig | None = None) -> None:
        self.config = config or MPPIConfig()

    def init(self, problem: Problem, carry: Carry | None = None) -> MPPIState:
        box = Box(problem)
        mean = box.carried(carry, "mean")
        return MPPIState(box, problem, mean)

    def ask(
        self, state: MPPIState, rng: np.random.Generator, injected: np.ndarray | None = None
    ) -> tuple[np.ndarray, MPPIState]:
        eps = rng.standard_normal((state.problem.population_size, state.problem.dim))
        x = state.box.from_unit(state.mean + 2 * self.config.sigma_scale * eps)
        return with_injected(x, injected), state

    def tell(
        self, state: MPPIState, solutions: np.ndarray, fitness: np.ndarray, asked: bool = True
    ) -> MPPIState:
        weights = softmax_weights(fitness, self.config.temperature)
        if weights is None:
            return state
        y = state.box.to_unit(np.asarray(solutions, dtype=np.float64))
        return dataclasses.replace(state, mean=weights @ y)

    def carry(self, state: MPPIState) -> Carry:
        return {"mean": state.box.from_unit(state.mean)}

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        return 8 * (6 * population_size * dim + 4 * dim)
