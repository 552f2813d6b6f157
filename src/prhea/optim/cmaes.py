"""CMA-ES with the paper's settings, behind `prhea.optim.base.Optimizer`.

A fresh CMA-ES starts every planning cycle (the paper's, Algorithm 1 line 2), so it carries
nothing between cycles: mean at the middle of the action box, step size sigma0 =
`sigma_scale` x (upper - lower) (0.3 in the paper), identity covariance, NP = 4 + floor(3 ln
D), mu = floor(NP / 2) parents with the usual log weights. Every sample is clipped to the
bounds, and the clipped vector is what the optimiser is told. Fitness is *maximised*.

`CMAES` is prhea's own (mu/mu_w, lambda)-CMA-ES (Hansen's tutorial, arXiv:1604.00772, with
its default constants), written for a planner's budget: one generation of D = 60 costs about
0.1 ms against about 1.2 ms for pycma, which is a tenth of a Hopper generation on 2 threads
(docs/benchmarks.md). It factors C by Cholesky, C = A A^T, samples A z and whitens the
evolution path with A^-1, on the lazy schedule of the tutorial. `PyCMA` wraps pycma, by
CMA-ES's author, behind the same interface, as the reference to compare against.

Both draw every random number from the `np.random.Generator` given to `ask`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg.lapack

from prhea.optim.base import (
    Box,
    Carry,
    Problem,
    order,
    paper_population_size,
    positive,
    with_injected,
)

__all__ = ["CMAES", "CMAESConfig", "PyCMA", "paper_population_size"]


@dataclass(frozen=True)
class CMAESConfig:
    """CMA-ES's one setting (its other constants are the tutorial's defaults)."""

    sigma_scale: float = field(
        default=0.3, metadata={"help": "initial step size, a fraction of each action's range"}
    )

    def __post_init__(self) -> None:
        positive("sigma scale", self.sigma_scale)


@dataclass(frozen=True)
class _Constants:
    """CMA-ES's constants for one (D, NP): the tutorial's defaults."""

    dim: int
    population_size: int
    mu: int
    weights: np.ndarray
    mueff: float
    cc: float
    cs: float
    c1: float
    cmu: float
    damps: float
    chi_n: float
    decompose_every: int

    @classmethod
    def of(cls, n: int, lam: int) -> _Constants:
        mu = lam // 2
        weights = math.log((lam + 1) / 2) - np.log(np.arange(1, mu + 1))
        weights = weights / weights.sum()
        mueff = 1.0 / np.sum(weights**2)
        c1 = 2 / ((n + 1.3) ** 2 + mueff)
        cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
        cs = (mueff + 2) / (n + mueff + 5)
        return cls(
            dim=n,
            population_size=lam,
            mu=mu,
            weights=weights,
            mueff=mueff,
            cc=(4 + mueff / n) / (n + 4 + 2 * mueff / n),
            cs=cs,
            c1=c1,
            cmu=cmu,
            damps=1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs,
            chi_n=math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2)),
            decompose_every=max(1, int(1 / (c1 + cmu) / n / 10)),
        )


@dataclass(frozen=True)
class CMAESState:
    """One CMA-ES run in the unit box: distribution, evolution paths, and C's factor A
    (lower triangular, C = A A^T at the last decomposition) with its inverse."""

    box: Box
    constants: _Constants
    mean: np.ndarray
    sigma: float
    pc: np.ndarray
    ps: np.ndarray
    cov: np.ndarray
    factor: np.ndarray
    factor_inv: np.ndarray
    generation: int = 0


class CMAES:
    """prhea's (mu/mu_w, lambda)-CMA-ES with rank-one and rank-mu updates."""

    name = "cmaes"
    Config = CMAESConfig

    def __init__(self, config: CMAESConfig | None = None) -> None:
        self.config = config or CMAESConfig()

    def init(self, problem: Problem, carry: Carry | None = None) -> CMAESState:
        n = problem.dim
        return CMAESState(
            box=Box(problem),
            constants=_Constants.of(n, problem.population_size),
            mean=np.zeros(n),
            sigma=2 * self.config.sigma_scale,  # (high - low) is 2 in unit coordinates
            pc=np.zeros(n),
            ps=np.zeros(n),
            cov=np.eye(n),
            factor=np.eye(n),
            factor_inv=np.eye(n),
        )

    def ask(
        self, state: CMAESState, rng: np.random.Generator, injected: np.ndarray | None = None
    ) -> tuple[np.ndarray, CMAESState]:
        z = rng.standard_normal((state.constants.population_size, state.constants.dim))
        x = state.box.from_unit(state.mean + state.sigma * z @ state.factor.T)
        return with_injected(x, injected), state

    def tell(
        self, state: CMAESState, solutions: np.ndarray, fitness: np.ndarray, asked: bool = True
    ) -> CMAESState:
        """The update uses the told solutions themselves, so unasked ones need nothing else."""
        k = state.constants
        y = state.box.to_unit(np.asarray(solutions, dtype=np.float64))
        elite = y[order(np.asarray(fitness, dtype=np.float64))[: k.mu]]
        steps = (elite - state.mean) / state.sigma
        step = k.weights @ steps
        mean = k.weights @ elite

        cs, cc, c1, cmu = k.cs, k.cc, k.c1, k.cmu
        ps = (1 - cs) * state.ps + math.sqrt(cs * (2 - cs) * k.mueff) * (state.factor_inv @ step)
        ps_norm = float(np.linalg.norm(ps))
        decay = math.sqrt(1 - (1 - cs) ** (2 * (state.generation + 1)))
        hsig = ps_norm / decay / k.chi_n < 1.4 + 2 / (k.dim + 1)
        pc = (1 - cc) * state.pc + hsig * math.sqrt(cc * (2 - cc) * k.mueff) * step
        rank_mu = (steps * k.weights[:, None]).T @ steps
        keep = 1 - c1 - cmu + (1 - hsig) * c1 * cc * (2 - cc)
        cov = keep * state.cov + c1 * np.outer(pc, pc) + cmu * rank_mu
        sigma = state.sigma * math.exp((cs / k.damps) * (ps_norm / k.chi_n - 1))
        generation = state.generation + 1
        factor, factor_inv = state.factor, state.factor_inv
        if generation % k.decompose_every == 0:
            cov, factor, factor_inv = _decompose(cov, factor, factor_inv)
        return dataclasses.replace(
            state,
            mean=mean,
            sigma=sigma,
            pc=pc,
            ps=ps,
            cov=cov,
            factor=factor,
            factor_inv=factor_inv,
            generation=generation,
        )

    def carry(self, state: CMAESState) -> Carry:
        return {}  # a fresh CMA-ES every cycle (the paper's)

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        # C, A, A^-1, and the update's rank-one, rank-mu and sum temporaries: 8 D x D.
        return 8 * (8 * dim * dim + 4 * population_size * dim)


def _decompose(
    cov: np.ndarray, factor: np.ndarray, factor_inv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C symmetrised, and its Cholesky factor A with A^-1; the last ones where C is
    numerically degenerate."""
    cov = (cov + cov.T) / 2
    try:
        new_factor = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return cov, factor, factor_inv
    inverse, info = scipy.linalg.lapack.dtrtri(new_factor, lower=1)
    if info != 0:
        return cov, factor, factor_inv
    return cov, new_factor, inverse


@dataclass
class PyCMAState:
    """pycma's `CMAEvolutionStrategy`, which is mutable: a told state replaces the old one,
    which must not be used again."""

    box: Box
    es: Any
    randn: _Randn
    # the rows `ask` injected, as returned and as pycma asked them (its archive's keys,
    # which differ from the injected rows by round-off): `tell` gives pycma its own back
    injected: tuple[np.ndarray, list[np.ndarray]] | None = None


class _Randn:
    """pycma's `randn` option: standard normal draws from the generator `ask` was given.
    An object rather than a closure, so that a deep copy of an ES draws through its own."""

    def __init__(self) -> None:
        self.rng: np.random.Generator | None = None

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


def _check_points(es: Any, unit: list[np.ndarray]) -> list[int] | None:
    """`check_points` for pycma's `tell`: [] where its repair would leave every solution as it
    is, None (its default) otherwise. Its default repairs each solution it did not sample (the
    clipped ones, most of a generation), which is to clip its Mahalanobis step, one vector at
    a time: a quarter of a Hopper generation's ask and tell, where it changed none. Here the
    steps of all solutions are measured at once, with a margin far above round-off, so that
    pycma does the same either way."""
    if all(x in es.sent_solutions for x in unit):
        return None  # nothing for it to repair
    es._try_update_sm_now()  # what its first repair does first
    dx = (np.asarray(unit) - np.asarray(es.mean)) / es.sigma_vec.scaling
    norms = np.sqrt(np.sum((dx @ es.sm.B / es.sm.D) ** 2, axis=1)) / es.sigma
    upper = es.N**0.5 + 2 * es.N / (es.N + 2)  # where `repair_genotype` clips
    return [] if norms.max() < (1 - 1e-6) * upper else None


class PyCMA:
    """pycma's `CMAEvolutionStrategy` behind the same interface (the reference optimiser).

    pycma's constructor re-seeds NumPy's global generator when given a seed, so it gets
    `seed=nan` and a `randn` that draws from the generator given to `ask`; bounds are applied
    by clipping here, as its `bounds` option would ignore changes made to asked vectors.
    Solutions told with `asked=False` are injected and asked for, which is the order pycma
    accepts them in.
    """

    name = "pycma"
    Config = CMAESConfig
    min_population_size = 3  # pycma refuses 2 (its mu would be 1 of 2 with no mirrors)

    def __init__(self, config: CMAESConfig | None = None) -> None:
        self.config = config or CMAESConfig()
        self._fresh: dict[tuple[int, int], Any] = {}

    def init(self, problem: Problem, carry: Carry | None = None) -> PyCMAState:
        # pycma's constructor parses its options' docstrings (milliseconds per cycle); a
        # deep copy of a fresh ES made once per problem size is the same fresh ES
        key = (problem.dim, problem.population_size)
        if key not in self._fresh:
            self._fresh[key] = self._construct(problem)
        es = copy.deepcopy(self._fresh[key])
        return PyCMAState(Box(problem), es, es.opts["randn"])

    def _construct(self, problem: Problem) -> Any:
        import cma

        options = {
            "popsize": problem.population_size,
            "CMA_mu": problem.population_size // 2,
            "seed": np.nan,
            "randn": _Randn(),
            # plain CSA step-size control and no mirrored samples, as in the paper's CMA-ES
            # (pycma picks TPA and mirrors for large D; mirrors do not survive clipping)
            "CMA_mirrors": 0,
            "AdaptSigma": cma.sigma_adaptation.CMAAdaptSigmaCSA,
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        es = cma.CMAEvolutionStrategy(np.zeros(problem.dim), 2 * self.config.sigma_scale, options)
        # its data logger serves `cma.fmin` and `plot` only, never ask or tell, and was a
        # third of the cost of each cycle's deep copy
        es.logger = None
        return es

    def ask(
        self, state: PyCMAState, rng: np.random.Generator, injected: np.ndarray | None = None
    ) -> tuple[np.ndarray, PyCMAState]:
        state.randn.rng = rng
        if injected is not None:
            injected = np.atleast_2d(np.asarray(injected, dtype=np.float64))
            state.es.inject(list(state.box.to_unit(injected)), force=True)
        unit = state.es.ask()
        x = with_injected(state.box.from_unit(np.array(unit)), injected)
        if injected is not None:  # verbatim: undo the unit map's round-off
            state.injected = (x[: len(injected)].copy(), unit[: len(injected)])
        return x, state

    def tell(
        self, state: PyCMAState, solutions: np.ndarray, fitness: np.ndarray, asked: bool = True
    ) -> PyCMAState:
        solutions = np.asarray(solutions, dtype=np.float64)
        if not asked:
            # pycma takes one tell per ask: start its iteration by asking for the told
            # solutions, injected, so that they are its whole population. It draws nothing
            # then (no generator is set, so a draw would fail loudly).
            if len(solutions) != state.es.popsize:
                raise ValueError(
                    f"pycma is told whole populations: {len(solutions)} != {state.es.popsize}"
                )
            state.randn.rng = None
            state.es.inject(list(state.box.to_unit(solutions)), force=True)
            # told as asked (they differ from ours by round-off), so that pycma recognises
            # them as injected and bounds their steps as it does for external solutions
            unit = state.es.ask()
        else:
            unit = list(state.box.to_unit(solutions))
            if state.injected is not None:  # told as pycma asked them: it knows them so
                rows, asked_unit = state.injected
                for i, row in enumerate(rows[: len(unit)]):
                    if np.array_equal(solutions[i], row):
                        unit[i] = asked_unit[i]
        state.injected = None
        fitness = np.where(np.isnan(fitness), -np.inf, np.asarray(fitness, dtype=np.float64))
        # pycma minimises and dislikes infinities: map -inf to a very bad finite value.
        cost = np.where(np.isfinite(fitness), -fitness, 1e300)
        state.es.tell(unit, list(cost), check_points=_check_points(state.es, unit))
        return state

    def carry(self, state: PyCMAState) -> Carry:
        return {}

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        # pycma keeps C, its eigenbasis B and several D x D products during an update.
        return 8 * (10 * dim * dim + 8 * population_size * dim)
