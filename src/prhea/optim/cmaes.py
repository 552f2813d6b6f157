"""CMA-ES behind a small ask/tell interface, with the paper's settings.

A fresh optimiser is made every planning cycle (NOTES.md): mean at the middle of the action
box, step size sigma0 = 0.3 x (upper - lower), identity covariance, NP = 4 + floor(3 ln D),
mu = floor(NP / 2) parents with the usual log weights. Every sample is clipped to the bounds,
and the clipped vector is what the optimiser is told. Fitness is *maximised*.

`CMAES` is prhea's own (mu/mu_w, lambda)-CMA-ES (Hansen's tutorial, arXiv:1604.00772, with
its default constants), written for a planner's budget: one generation of D = 60 costs about
0.1 ms against about 1.2 ms for pycma, which is a tenth of a Hopper generation on 2 threads
(docs/benchmarks.md). It factors C by Cholesky, C = A A^T, samples A z and whitens the
evolution path with A^-1, on the lazy schedule of the tutorial. `PyCMA` wraps pycma, by
CMA-ES's author, behind the same interface, as the reference to compare against.

Both draw every random number from the `np.random.Generator` they are given.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import scipy.linalg.lapack


def paper_population_size(dim: int) -> int:
    """NP = 4 + floor(3 ln D), the paper's and CMA-ES's default."""
    return 4 + int(math.floor(3 * math.log(dim)))


class Optimizer(Protocol):
    """One CMA-ES run: ask for a population, tell its fitness (to maximise)."""

    population_size: int

    def ask(self, injected: np.ndarray | None = None) -> np.ndarray:
        """(NP, D) candidates within the bounds; the first rows are `injected`, verbatim."""
        ...

    def tell(self, solutions: np.ndarray, fitness: np.ndarray) -> None:
        """Update from the told `solutions` (NP, D) and their fitness (higher is better)."""
        ...


class _Box:
    """The affine map between the action box and [-1, 1]^D, in which CMA-ES runs."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if low.shape != high.shape or low.ndim != 1 or not np.all(high > low):
            raise ValueError("bounds must be 1-d arrays with high > low")
        self.low, self.high = low, high
        self.center, self.half = (high + low) / 2, (high - low) / 2

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        return (x - self.center) / self.half

    def from_unit(self, y: np.ndarray) -> np.ndarray:
        return np.clip(self.center + self.half * y, self.low, self.high)


def _order(fitness: np.ndarray) -> np.ndarray:
    """Indices from best to worst; NaN counts as the worst fitness."""
    fitness = np.where(np.isnan(fitness), -np.inf, fitness)
    return np.argsort(-fitness, kind="stable")


class CMAES:
    """prhea's (mu/mu_w, lambda)-CMA-ES with rank-one and rank-mu updates.

    `low`/`high` are the bounds of each coordinate (D,); `sigma_scale` x (high - low) is the
    initial step size of each coordinate.
    """

    def __init__(
        self,
        low: np.ndarray,
        high: np.ndarray,
        rng: np.random.Generator,
        population_size: int | None = None,
        sigma_scale: float = 0.3,
    ) -> None:
        self.box = _Box(low, high)
        self.rng = rng
        n = self.dim = self.box.low.size
        lam = self.population_size = population_size or paper_population_size(n)
        if lam < 2:
            raise ValueError(f"population size must be >= 2, got {lam}")
        mu = self.mu = lam // 2
        weights = math.log((lam + 1) / 2) - np.log(np.arange(1, mu + 1))
        self.weights = weights / weights.sum()
        mueff = self.mueff = 1.0 / np.sum(self.weights**2)
        self.cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
        self.cs = (mueff + 2) / (n + mueff + 5)
        self.c1 = 2 / ((n + 1.3) ** 2 + mueff)
        self.cmu = min(1 - self.c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
        self.damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + self.cs
        self.chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        self.decompose_every = max(1, int(1 / (self.c1 + self.cmu) / n / 10))

        self.mean = np.zeros(n)
        self.sigma = 2 * sigma_scale  # (high - low) is 2 in unit coordinates
        self.pc = np.zeros(n)
        self.ps = np.zeros(n)
        self.cov = np.eye(n)
        self.factor = np.eye(n)  # A, lower triangular, C = A A^T at the last decomposition
        self.factor_inv = np.eye(n)
        self.generation = 0

    def ask(self, injected: np.ndarray | None = None) -> np.ndarray:
        z = self.rng.standard_normal((self.population_size, self.dim))
        x = self.box.from_unit(self.mean + self.sigma * z @ self.factor.T)
        if injected is not None:
            injected = np.atleast_2d(np.asarray(injected, dtype=np.float64))
            x[: len(injected)] = injected
        return x

    def tell(self, solutions: np.ndarray, fitness: np.ndarray) -> None:
        y = self.box.to_unit(np.asarray(solutions, dtype=np.float64))
        elite = y[_order(np.asarray(fitness, dtype=np.float64))[: self.mu]]
        steps = (elite - self.mean) / self.sigma
        step = self.weights @ steps
        self.mean = self.weights @ elite

        cs, cc, c1, cmu = self.cs, self.cc, self.c1, self.cmu
        self.ps = (1 - cs) * self.ps + math.sqrt(cs * (2 - cs) * self.mueff) * (
            self.factor_inv @ step
        )
        ps_norm = float(np.linalg.norm(self.ps))
        decay = math.sqrt(1 - (1 - cs) ** (2 * (self.generation + 1)))
        hsig = ps_norm / decay / self.chi_n < 1.4 + 2 / (self.dim + 1)
        self.pc = (1 - cc) * self.pc + hsig * math.sqrt(cc * (2 - cc) * self.mueff) * step
        rank_mu = (steps * self.weights[:, None]).T @ steps
        keep = 1 - c1 - cmu + (1 - hsig) * c1 * cc * (2 - cc)
        self.cov = keep * self.cov + c1 * np.outer(self.pc, self.pc) + cmu * rank_mu
        self.sigma *= math.exp((cs / self.damps) * (ps_norm / self.chi_n - 1))
        self.generation += 1
        if self.generation % self.decompose_every == 0:
            self._decompose()

    def _decompose(self) -> None:
        self.cov = (self.cov + self.cov.T) / 2
        try:
            factor = np.linalg.cholesky(self.cov)
        except np.linalg.LinAlgError:
            return  # keep the last factor; C is numerically degenerate
        inverse, info = scipy.linalg.lapack.dtrtri(factor, lower=1)
        if info != 0:
            return
        self.factor, self.factor_inv = factor, inverse


class PyCMA:
    """pycma's `CMAEvolutionStrategy` behind the same interface (the reference optimiser).

    pycma's constructor re-seeds NumPy's global generator when given a seed (NOTES.md), so it
    gets `seed=nan` and a `randn` that draws from our generator; bounds are applied by
    clipping here, as its `bounds` option would ignore changes made to asked vectors.
    """

    def __init__(
        self,
        low: np.ndarray,
        high: np.ndarray,
        rng: np.random.Generator,
        population_size: int | None = None,
        sigma_scale: float = 0.3,
    ) -> None:
        import cma

        self.box = _Box(low, high)
        n = self.box.low.size
        self.population_size = population_size or paper_population_size(n)
        options = {
            "popsize": self.population_size,
            "CMA_mu": self.population_size // 2,
            "seed": np.nan,
            "randn": lambda *shape: rng.standard_normal(shape),
            # plain CSA step-size control and no mirrored samples, as in the paper's CMA-ES
            # (pycma picks TPA and mirrors for large D; mirrors do not survive clipping)
            "CMA_mirrors": 0,
            "AdaptSigma": cma.sigma_adaptation.CMAAdaptSigmaCSA,
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        self.es = cma.CMAEvolutionStrategy(np.zeros(n), 2 * sigma_scale, options)

    def ask(self, injected: np.ndarray | None = None) -> np.ndarray:
        if injected is not None:
            injected = np.atleast_2d(np.asarray(injected, dtype=np.float64))
            self.es.inject(list(self.box.to_unit(injected)), force=True)
        x = self.box.from_unit(np.array(self.es.ask()))
        if injected is not None:
            x[: len(injected)] = injected  # undo the unit map's round-off
        return x

    def tell(self, solutions: np.ndarray, fitness: np.ndarray) -> None:
        fitness = np.where(np.isnan(fitness), -np.inf, np.asarray(fitness, dtype=np.float64))
        # pycma minimises and dislikes infinities: map -inf to a very bad finite value.
        cost = np.where(np.isfinite(fitness), -fitness, 1e300)
        self.es.tell(list(self.box.to_unit(np.asarray(solutions))), list(cost))


OPTIMIZERS = {"cmaes": CMAES, "pycma": PyCMA}
