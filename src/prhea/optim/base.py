"""The interface every action-sequence optimiser implements, and what they share.

The style is evosax's: an optimiser object holds only its fixed settings (a frozen, typed
config); everything that changes lives in an explicit state that its methods take and return;
every random number comes from the `np.random.Generator` passed to `ask`. One planning cycle
(Algorithm 1, lines 1-21) runs

    state = optimizer.init(problem, carry)          # carry: from the previous cycle, or {}
    for each generation:
        solutions, state = optimizer.ask(state, rng, injected)   # or, for p-RHEA's
        state = optimizer.tell(state, solutions, fitness)        # generation 1, only
                                                                 # tell(..., asked=False)
    carry = optimizer.carry(state)                  # the planner shifts it by T steps

The contract:
- Solutions are rows of D parameters within the problem's bounds (per-step actions or
  knots, `prhea.optim.controls`); fitness is *maximised*; NaN and -inf are the worst.
- `ask(state, rng, injected)` returns candidates whose first rows are `injected`, verbatim
  (the planner injects the shifted previous best as individual 0 of generation 1).
- `tell(state, solutions, fitness, asked=False)` tells solutions the optimiser never asked
  for: p-RHEA's generation 1, the policy rollouts, which replace the optimiser's own first
  population. Every optimiser accepts it in place of an `ask` (pycma needs its own ask
  and inject around it, which `PyCMA` does).
- `carry(state)` names the (..., D) arrays of parameter vectors (means, elites) that the
  optimiser wants in its next cycle. The planner shifts every row by the T executed steps
  (the freed tail takes the middle of the action box) and hands them to the next `init`.
  CMA-ES carries nothing (the paper starts it fresh every cycle); MPPI and iCEM carry their
  mean, iCEM its elites, predictive sampling its nominal sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

Carry = dict[str, np.ndarray]
"""Named arrays of parameter vectors, last axis D, carried from one cycle to the next."""


def paper_population_size(dim: int) -> int:
    """NP = 4 + floor(3 ln D), the paper's and CMA-ES's default."""
    return 4 + int(math.floor(3 * math.log(dim)))


@dataclass(frozen=True)
class Problem:
    """What is searched: D parameters within [low, high], NP candidates a generation.

    A row is a sequence of `sequence_length` time steps of D / `sequence_length` values each,
    time-major (None: D steps of one value); `generations` is NG, where it is known.
    """

    low: np.ndarray
    high: np.ndarray
    population_size: int
    sequence_length: int | None = None
    generations: int | None = None

    def __post_init__(self) -> None:
        low, high = np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)
        if low.shape != high.shape or low.ndim != 1 or not np.all(high > low):
            raise ValueError("bounds must be 1-d arrays with high > low")
        if self.population_size < 2:
            raise ValueError(f"population size must be >= 2, got {self.population_size}")
        if self.sequence_length is not None and low.size % self.sequence_length:
            raise ValueError("the dimension must be a multiple of the sequence length")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def dim(self) -> int:
        return self.low.size


class Optimizer(Protocol):
    """An action-sequence optimiser: fixed settings in `config`, state passed explicitly."""

    config: Any

    def init(self, problem: Problem, carry: Carry) -> Any:
        """A fresh state for one planning cycle; `carry` is the shifted `carry(state)` of the
        previous cycle, or {} at the start of an episode."""
        ...

    def ask(
        self, state: Any, rng: np.random.Generator, injected: np.ndarray | None = None
    ) -> tuple[np.ndarray, Any]:
        """Candidates (n, D) within the bounds, the first rows `injected` verbatim."""
        ...

    def tell(
        self, state: Any, solutions: np.ndarray, fitness: np.ndarray, asked: bool = True
    ) -> Any:
        """The state updated from `solutions` (n, D) and their fitness (higher is better);
        `asked=False` for solutions that `ask` did not return (p-RHEA's generation 1)."""
        ...

    def carry(self, state: Any) -> Carry:
        """What the next cycle starts from, before the planner shifts it."""
        ...

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        """An upper estimate of the bytes the state and one generation's updates take."""
        ...


class Box:
    """The affine map between the search box and [-1, 1]^D, in which the optimisers run."""

    def __init__(self, problem: Problem) -> None:
        self.low, self.high = problem.low, problem.high
        self.center, self.half = (self.high + self.low) / 2, (self.high - self.low) / 2

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        return (x - self.center) / self.half

    def from_unit(self, y: np.ndarray) -> np.ndarray:
        return np.clip(self.center + self.half * y, self.low, self.high)

    def carried(self, carry: Carry | None, name: str, rows: int | None = None) -> np.ndarray:
        """The carried vector(s) `name` in unit coordinates; where the carry has none, the
        middle of the box (one vector, or `rows` = 0 vectors)."""
        if carry and name in carry:
            return self.to_unit(carry[name])
        return np.zeros(len(self.center) if rows is None else (rows, len(self.center)))


def order(fitness: np.ndarray) -> np.ndarray:
    """Indices from best to worst; NaN counts as the worst fitness."""
    fitness = np.where(np.isnan(fitness), -np.inf, fitness)
    return np.argsort(-fitness, kind="stable")


def with_injected(x: np.ndarray, injected: np.ndarray | None) -> np.ndarray:
    """`x` with its first rows replaced by `injected`, verbatim."""
    if injected is not None:
        injected = np.atleast_2d(np.asarray(injected, dtype=np.float64))
        x[: len(injected)] = injected
    return x


def positive(name: str, value: float) -> None:
    if not 0 < value < math.inf:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
