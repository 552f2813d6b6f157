"""Frozen settings with the paper's defaults (Section IV, Table IV)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from prhea.optim import OPTIMIZERS, SHARED_OPTIONS, option_fields
from prhea.optim.controls import INTERPOLATIONS

# How the networks' updates run (`prhea.learner`): the native C step where it is built, or JAX.
LEARNERS = ("auto", "native", "jax")


class LearnerUnavailableError(ValueError):
    """The learner asked for is not built on this machine (raised by `prhea.learner`; here
    so that the CLI can catch it without importing JAX)."""


class PlannerSettingsError(ValueError):
    """Planner settings that contradict the task's problem size, such as more iCEM elites
    than samples (raised by `prhea.planner` before any work)."""


class MemoryBoundError(ValueError):
    """Settings whose planning cycle would not fit in the machine's free memory (raised by
    `prhea.planner` before any work)."""


@dataclass(frozen=True)
class PlannerConfig:
    """One RHEA planning cycle (Algorithm 1, lines 1-21).

    The defaults are Table I's RHEA H=20, NG=20 with CMA-ES over per-step actions; p-RHEA
    plays with H=20, NG=5. Every field is a plain value, so a flat dict of field names
    (a grid's algorithm, a run's config.json) builds one: `PlannerConfig(**fields)`.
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
    value_weight: float = 1.0
    """Not in the paper (which is 1): the weight of gamma^L V(s_L) in a sequence's fitness
    under a prior. 0 plans with the policy's first generation and the H-step return alone;
    the value targets of training bootstrap from V(s_L) whatever the weight."""
    sigma_scale: float = 0.3
    """The search's initial (CMA-ES, iCEM) or sampling (MPPI, predictive sampling) standard
    deviation, as a fraction of each action's range."""
    optimizer: str = "cmaes"
    """Action-sequence optimiser, a name of `prhea.optim.OPTIMIZERS`: 'cmaes' (prhea's own
    CMA-ES), 'pycma', 'icem', 'mppi' or 'ps' (predictive sampling)."""
    knots: int | None = None
    """Knots per sequence K (1 to H); None searches per-step actions (the paper's)."""
    interpolation: str = "zero"
    """Actions between knots: 'zero' (hold), 'linear' or 'cubic'."""
    temperature: float | None = None
    """MPPI's temperature; None: its default. The fields below belong to one optimiser
    each (`prhea.optim`'s configs hold their defaults and meaning)."""
    elites: int | None = None
    """iCEM's elite set size K."""
    noise_beta: float | None = None
    """iCEM's colored-noise exponent beta."""
    elite_keep: float | None = None
    """iCEM's fraction of elites reused."""
    population_decay: float | None = None
    """iCEM's population decay factor gamma."""
    momentum: float | None = None
    """iCEM's momentum alpha of the mean and std."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.generations < 1:
            raise ValueError(f"generations must be >= 1, got {self.generations}")
        if self.population_size is not None and self.population_size < 2:
            raise ValueError(f"population size must be >= 2, got {self.population_size}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 <= self.value_weight < math.inf:  # also refuses NaN
            raise ValueError(f"value-weight must be a finite number >= 0, got {self.value_weight}")
        for name in ("sigma_scale", "reward_scale"):  # as the command line's ranges
            if not 0 < getattr(self, name) < math.inf:  # also refuses NaN
                raise ValueError(
                    f"{name.replace('_', '-')} must be a finite number > 0, got "
                    f"{getattr(self, name)}"
                )
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; choose from {', '.join(OPTIMIZERS)}"
            )
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"unknown interpolation {self.interpolation!r}; choose from "
                f"{', '.join(INTERPOLATIONS)}"
            )
        if self.knots is None and self.interpolation != "zero":
            raise ValueError("--interpolation needs --knots")
        if self.knots is not None and (
            isinstance(self.knots, bool) or not isinstance(self.knots, int)
        ):
            raise ValueError(f"knots must be an integer, got {self.knots!r}")
        if self.knots is not None and not 1 <= self.knots <= self.horizon:
            raise ValueError(f"knots must be between 1 and the horizon {self.horizon}")
        if self.knots is not None and self.interpolation != "zero" and self.knots < 2:
            raise ValueError(f"{self.interpolation} interpolation needs at least 2 knots")
        for name, (_, owners) in option_fields().items():
            if getattr(self, name) is not None and self.optimizer not in owners:
                raise ValueError(
                    f"--{name.replace('_', '-')} is an option of {' and '.join(owners)}, "
                    f"not of {self.optimizer}"
                )
        OPTIMIZERS[self.optimizer].Config(**self.optimizer_settings())  # checks the values

    def optimizer_settings(self) -> dict[str, Any]:
        """The optimiser's config fields that are set here (the rest keep its defaults)."""
        names = {f.name for f in dataclasses.fields(OPTIMIZERS[self.optimizer].Config)}
        settings = {name: getattr(self, name) for name in names if name not in SHARED_OPTIONS}
        settings = {name: value for name, value in settings.items() if value is not None}
        settings.update({name: getattr(self, name) for name in SHARED_OPTIONS if name in names})
        return settings


# Simulator-step budgets of the paper's training runs (Section IV-B).
LONG_BUDGET_TASKS = ("Ant-v5", "HalfCheetah-v5", "Humanoid-v5", "Swimmer-v5")


def default_budget(env_id: str) -> int:
    return 50_000_000 if env_id in LONG_BUDGET_TASKS else 10_000_000


@dataclass(frozen=True)
class LearnConfig:
    """Learning settings of Table IV."""

    learning_rate: float = 3e-3
    """RMSProp learning rate."""
    rms_decay: float = 0.99
    """RMSProp decay factor."""
    rms_eps: float = 1e-5
    """RMSProp epsilon."""
    max_grad_norm: float = 0.5
    """Gradient clipping by global norm."""
    batch_size: int = 32
    """Minibatch size."""
    updates_per_cycle: int = 50
    """Training times per cycle NT."""

    def __post_init__(self) -> None:
        # the command line's ranges (its `_positive_float`, `_probability`), for grids too
        for name in ("learning_rate", "rms_eps", "max_grad_norm"):
            if not 0 < getattr(self, name) < math.inf:  # also refuses NaN
                raise ValueError(
                    f"{name.replace('_', '-')} must be a finite number > 0, got "
                    f"{getattr(self, name)}"
                )
        if not 0 < self.rms_decay <= 1:
            raise ValueError(f"rms-decay must be in (0, 1], got {self.rms_decay}")
        for name in ("batch_size", "updates_per_cycle"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('_', '-')} must be >= 1")
