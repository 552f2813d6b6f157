"""One RHEA planning cycle (Algorithm 1, lines 1-21), on an exact forward model.

A cycle starts a fresh CMA-ES over the H x action_dim sequence, evaluates NG generations of
NP sequences on the forward model, and returns the best individual of all generations.
Individual 0 of generation 1 is the previous cycle's best, shifted by the steps executed.

p-RHEA (issue #3) plugs in through `Prior`: it replaces generation 1 by closed-loop policy
rollouts and adds gamma^L V(s_L) to the fitness; the loop itself is the same.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from prhea.config import PlannerConfig
from prhea.optim.cmaes import OPTIMIZERS, paper_population_size
from prhea.sim.mujoco import ForwardModel, Rollout, SimState


class Prior(Protocol):
    """Learned knowledge for p-RHEA: a policy for generation 1 and a value for s_L."""

    def first_generation(
        self, model: ForwardModel, state: SimState, population: int, horizon: int
    ) -> Rollout:
        """NP closed-loop rollouts of the policy from `state` (Algorithm 1, line 4)."""
        ...

    def value(self, obs: np.ndarray) -> np.ndarray | None:
        """V(s) for observations (N, obs_dim), or None while the value is not used yet."""
        ...


@dataclass(frozen=True)
class PlanResult:
    """The best individual of a cycle and what it cost.

    `rewards` are the env's rewards of the best sequence (0 after `length`), `returns[t]` its
    discounted, reward-scaled returns R_t for t < L (the value targets, Algorithm 1 line 18).
    """

    actions: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray
    length: int
    terminated: bool
    fitness: float
    sim_steps: int
    sim_seconds: float
    wall_seconds: float


class Planner:
    """RHEA over a forward model: `plan(state)` per cycle, then `advance(T)` after acting."""

    def __init__(
        self,
        model: ForwardModel,
        config: PlannerConfig,
        rng: np.random.Generator,
        prior: Prior | None = None,
    ) -> None:
        self.model = model
        self.config = config
        self.rng = rng
        self.prior = prior
        horizon, action_dim = config.horizon, model.action_dim
        self.dim = horizon * action_dim
        self.population_size = config.population_size or paper_population_size(self.dim)
        self.low = np.tile(model.action_low, horizon)
        self.high = np.tile(model.action_high, horizon)
        self.discount = config.gamma ** np.arange(horizon + 1)
        self._warm_start: np.ndarray | None = None
        self._best: np.ndarray | None = None
        # CMA-ES's small matrix products gain nothing from BLAS threads, whose spinning
        # steals the cores from the simulation threads (measured: Humanoid 0.45 -> 0.69).
        threadpool_limits(1, user_api="blas")

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._warm_start = self._best = None

    def warm_start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The warm start for the next cycle and the last best sequence (for checkpoints)."""
        return self._warm_start, self._best

    def set_warm_start(self, warm_start: np.ndarray | None, best: np.ndarray | None) -> None:
        self._warm_start, self._best = warm_start, best

    def advance(self, steps: int) -> None:
        """The env executed `steps` actions of the last plan: shift it into the warm start.

        The freed tail is the middle of the action box, where CMA-ES's mean starts.
        """
        if self._best is None:
            return
        action_dim = self.model.action_dim
        shifted = np.tile(
            (self.model.action_low + self.model.action_high) / 2, (self.config.horizon, 1)
        )
        keep = max(0, self.config.horizon - steps)
        shifted[:keep] = self._best.reshape(self.config.horizon, action_dim)[steps:]
        self._warm_start = shifted.reshape(-1)

    def plan(self, state: SimState) -> PlanResult:
        """Algorithm 1, lines 1-21: the best sequence of NG generations from `state`."""
        started = time.perf_counter()
        cfg, model = self.config, self.model
        optimizer = OPTIMIZERS[cfg.optimizer](
            self.low, self.high, self.rng, self.population_size, cfg.sigma_scale
        )
        shape = (self.population_size, cfg.horizon, model.action_dim)
        best: tuple[float, int, Rollout, np.ndarray] | None = None
        sim_steps, sim_seconds = 0, 0.0
        for generation in range(cfg.generations):
            t0 = time.perf_counter()
            solutions, rollout = self._population(generation, state, optimizer, shape)
            sim_seconds += time.perf_counter() - t0
            sim_steps += rollout.sim_steps
            fitness, final_value = self._fitness(rollout)
            optimizer.tell(solutions, fitness)
            i = int(np.argmax(np.where(np.isnan(fitness), -np.inf, fitness)))
            if best is None or fitness[i] > best[0]:
                best = (float(fitness[i]), i, rollout, final_value)
        assert best is not None
        fitness_best, i, rollout, final_value = best
        self._best = rollout.actions[i].reshape(-1).copy()
        length = int(rollout.lengths[i])
        return PlanResult(
            actions=rollout.actions[i].copy(),
            rewards=rollout.rewards[i].copy(),
            returns=self._returns(rollout.rewards[i, :length], final_value[i]),
            length=length,
            terminated=bool(rollout.terminated[i]),
            fitness=fitness_best,
            sim_steps=sim_steps,
            sim_seconds=sim_seconds,
            wall_seconds=time.perf_counter() - started,
        )

    def _population(
        self, generation: int, state: SimState, optimizer, shape: tuple[int, int, int]
    ) -> tuple[np.ndarray, Rollout]:
        """Generation g's solutions (NP, D) and their rollouts (Algorithm 1, lines 3-8)."""
        if generation == 0 and self.prior is not None:
            # Individual 0 is the shifted previous best, the rest are policy rollouts; CMA-ES
            # is told them as if it had sampled them.
            warm = self._warm_start is not None
            rollout = self.prior.first_generation(self.model, state, shape[0] - warm, shape[1])
            if warm:
                best = self.model.simulate(state, self._warm_start.reshape(1, *shape[1:]))
                rollout = _concatenate(best, rollout)
            return rollout.actions.reshape(shape[0], -1), rollout
        injected = self._warm_start if generation == 0 else None
        solutions = optimizer.ask(injected)
        return solutions, self.model.simulate(state, solutions.reshape(shape))

    def _fitness(self, rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
        """R_0 of each individual (Algorithm 1, lines 16-19) and its bootstrap term R_L."""
        cfg = self.config
        horizon = rollout.rewards.shape[1]
        returns = cfg.reward_scale * rollout.rewards @ self.discount[:horizon]
        final_value = np.zeros(len(returns))
        values = self.prior.value(rollout.final_obs) if self.prior is not None else None
        if values is not None:
            final_value = np.where(rollout.terminated, 0.0, values)
            returns = returns + self.discount[rollout.lengths] * final_value
        return np.where(rollout.diverged, -np.inf, returns), final_value

    def _returns(self, rewards: np.ndarray, final_value: float) -> np.ndarray:
        """R_t = c r_t + gamma R_{t+1}, R_L = the bootstrap value, for t < L."""
        out = np.empty(len(rewards))
        running = final_value
        for t in range(len(rewards) - 1, -1, -1):
            running = self.config.reward_scale * rewards[t] + self.config.gamma * running
            out[t] = running
        return out


def _concatenate(first: Rollout, second: Rollout) -> Rollout:
    """The individuals of `first` followed by those of `second`."""
    fields = ("actions", "rewards", "lengths", "terminated", "diverged", "final_obs")
    return Rollout(
        **{name: np.concatenate((getattr(first, name), getattr(second, name))) for name in fields}
    )
