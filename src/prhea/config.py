"""Frozen settings with the paper's defaults (Section IV, Table IV)."""

from __future__ import annotations

from dataclasses import dataclass

from prhea.optim.cmaes import OPTIMIZERS

# How the networks' updates run (`prhea.learner`): the native C step where it is built, or JAX.
LEARNERS = ("auto", "native", "jax")


class LearnerUnavailableError(ValueError):
    """The learner asked for is not built on this machine (raised by `prhea.learner`; here
    so that the CLI can catch it without importing JAX)."""


@dataclass(frozen=True)
class PlannerConfig:
    """One RHEA planning cycle (Algorithm 1, lines 1-21).

    The defaults are Table I's RHEA H=20, NG=20; p-RHEA plays with H=20, NG=5.
    """

    horizon: int = 20
    """Planning horizon H, in env steps."""
    generations: int = 20
    """Number of CMA-ES generations NG per cycle."""
    population_size: int | None = None
    """Population size NP; None gives the paper's 4 + floor(3 ln D), D = H x action_dim."""
    gamma: float = 0.99
    """Discount factor of the fitness."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this before discounting (the original's 0.1)."""
    sigma_scale: float = 0.3
    """CMA-ES initial step size, as a fraction of each action's range."""
    optimizer: str = "cmaes"
    """Action-sequence optimiser: 'cmaes' (prhea's own) or 'pycma'."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.generations < 1:
            raise ValueError(f"generations must be >= 1, got {self.generations}")
        if self.population_size is not None and self.population_size < 2:
            raise ValueError(f"population size must be >= 2, got {self.population_size}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not self.sigma_scale > 0:
            raise ValueError(f"sigma scale must be > 0, got {self.sigma_scale}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; choose from {', '.join(OPTIMIZERS)}"
            )


# Simulator-step budgets of the paper's training runs (Section IV-B).
LONG_BUDGET_TASKS = ("Ant-v5", "HalfCheetah-v5", "Humanoid-v5", "Swimmer-v5")


def default_budget(env_id: str) -> int:
    return 50_000_000 if env_id in LONG_BUDGET_TASKS else 10_000_000
