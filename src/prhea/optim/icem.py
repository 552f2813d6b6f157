"""The cross-entropy method with iCEM's improvements (Pinneri et al. 2020).

Each generation samples clip(mean + std * noise) with *colored* noise along the time axis
(power spectral density 1/f^beta, beta = `noise_beta`; 0 is white), keeps the best K
(`elites`) samples, and moves the mean and std towards theirs with momentum alpha
(`momentum`): mean <- alpha mean + (1 - alpha) mean(elites), the same for std. iCEM's other
changes to CEM:
- the population shrinks by the factor gamma (`population_decay`) every generation, to
  N_g = max(NP gamma^-g, 2K) (never above NP);
- a fraction xi (`elite_keep`) of the elites is reused in the next generation, and the
  shifted elites of the last cycle in generation 1;
- the mean is added to the population of the last generation;
- between cycles the mean is shifted by the executed steps and the std reset (`carry`).
The defaults are the paper's (beta 2, gamma 1.25, xi 0.3, alpha 0.1), with K = 4 for this
problem's populations of 12-24 (the paper's K is 10% of 100 to 400).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from prhea.optim.base import Box, Carry, Problem, order, positive, with_injected


@dataclass(frozen=True)
class ICEMConfig:
    sigma_scale: float = field(
        default=0.3, metadata={"help": "initial std, a fraction of each action's range"}
    )
    elites: int = field(default=4, metadata={"help": "iCEM/CEM: elite set size K"})
    noise_beta: float = field(
        default=2.0,
        metadata={"help": "iCEM: colored-noise exponent beta, PSD 1/f^beta (0: white)"},
    )
    elite_keep: float = field(
        default=0.3, metadata={"help": "iCEM: fraction xi of the elites reused"}
    )
    population_decay: float = field(
        default=1.25, metadata={"help": "iCEM: population shrink factor gamma per generation"}
    )
    momentum: float = field(
        default=0.1, metadata={"help": "iCEM: weight alpha of the old mean and std"}
    )

    def __post_init__(self) -> None:
        positive("sigma scale", self.sigma_scale)
        if isinstance(self.elites, bool) or not isinstance(self.elites, int):
            raise ValueError(f"elites must be an integer, got {self.elites!r}")
        if self.elites < 1:
            raise ValueError(f"elites must be >= 1, got {self.elites}")
        if not 0 <= self.noise_beta <= 4:
            raise ValueError(f"noise beta must be between 0 and 4, got {self.noise_beta}")
        if not 0 <= self.elite_keep <= 1:
            raise ValueError(f"elite keep must be between 0 and 1, got {self.elite_keep}")
        if not 1 <= self.population_decay < math.inf:
            raise ValueError(f"population decay must be >= 1, got {self.population_decay}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")


def colored_noise(rng: np.random.Generator, beta: float, shape: tuple[int, ...]) -> np.ndarray:
    """Gaussian noise of unit variance, correlated along the last axis, with power spectral
    density proportional to 1/f^beta (Timmer and Koenig's method: random Fourier amplitudes
    scaled by f^(-beta/2), frequencies below 1/T held at 1/T)."""
    length = shape[-1]
    if beta == 0 or length == 1:
        return rng.standard_normal(shape)
    freqs = np.fft.rfftfreq(length)
    freqs[0] = 1 / length
    scale = freqs ** (-beta / 2)
    real = rng.standard_normal((*shape[:-1], freqs.size)) * scale
    imag = rng.standard_normal((*shape[:-1], freqs.size)) * scale
    imag[..., 0] = 0.0  # the mean and (even lengths) the Nyquist term are real
    real[..., 0] *= math.sqrt(2)
    power = scale[1:] ** 2
    if length % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2)
        power = np.concatenate((power[:-1], power[-1:] / 2))
    std = 2 * math.sqrt(scale[0] ** 2 / 2 + power.sum()) / length
    return np.fft.irfft(real + 1j * imag, n=length) / std


@dataclass(frozen=True)
class ICEMState:
    """The sampling distribution (unit coordinates), the last elites (best first), and the
    shifted elites of the last cycle, reused in generation 1."""

    box: Box
    problem: Problem
    mean: np.ndarray
    std: np.ndarray
    elites: np.ndarray
    generation: int = 0


class ICEM:
    """CEM with colored noise, elite reuse, a shrinking population and a shifted mean."""

    name = "icem"
    Config = ICEMConfig

    def __init__(self, config: ICEMConfig | None = None) -> None:
        self.config = config or ICEMConfig()

    def init(self, problem: Problem, carry: Carry | None = None) -> ICEMState:
        box = Box(problem)
        mean = box.carried(carry, "mean")
        elites = box.carried(carry, "elites", rows=0)
        std = np.full(problem.dim, 2 * self.config.sigma_scale)  # reset every cycle
        return ICEMState(box, problem, mean, std, elites)

    def population(self, state: ICEMState) -> int:
        """N_g = max(NP gamma^-g, 2K), at most NP."""
        n = state.problem.population_size
        shrunk = int(n * self.config.population_decay ** (-state.generation))
        return min(n, max(shrunk, 2 * self.config.elites))

    def ask(
        self, state: ICEMState, rng: np.random.Generator, injected: np.ndarray | None = None
    ) -> tuple[np.ndarray, ICEMState]:
        cfg, problem = self.config, state.problem
        n = self.population(state)
        first = 0 if injected is None else len(np.atleast_2d(injected))
        kept = state.elites[: math.ceil(cfg.elite_keep * cfg.elites)]
        last = problem.generations is not None and state.generation == problem.generations - 1
        reused = np.concatenate((kept, state.mean[None])) if last else kept
        reused = reused[: max(0, n - first)]
        fresh = n - first - len(reused)
        steps = problem.sequence_length or problem.dim
        noise = colored_noise(rng, cfg.noise_beta, (fresh, problem.dim // steps, steps))
        noise = noise.transpose(0, 2, 1).reshape(fresh, problem.dim)  # time-major rows
        y = np.concatenate((np.zeros((first, problem.dim)), reused, state.mean + state.std * noise))
        return with_injected(state.box.from_unit(y), injected), state

    def tell(
        self, state: ICEMState, solutions: np.ndarray, fitness: np.ndarray, asked: bool = True
    ) -> ICEMState:
        cfg = self.config
        y = state.box.to_unit(np.asarray(solutions, dtype=np.float64))
        elites = y[order(np.asarray(fitness, dtype=np.float64))[: cfg.elites]]
        alpha = cfg.momentum
        return dataclasses.replace(
            state,
            mean=alpha * state.mean + (1 - alpha) * elites.mean(axis=0),
            std=alpha * state.std + (1 - alpha) * elites.std(axis=0),
            elites=elites,
            generation=state.generation + 1,
        )

    def carry(self, state: ICEMState) -> Carry:
        kept = state.elites[: math.ceil(self.config.elite_keep * self.config.elites)]
        return {"mean": state.box.from_unit(state.mean), "elites": state.box.from_unit(kept)}

    @staticmethod
    def memory_bytes(dim: int, population_size: int) -> int:
        return 8 * (8 * population_size * dim + 8 * dim)
