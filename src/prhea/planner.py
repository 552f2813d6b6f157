"""One RHEA planning cycle (Algorithm 1, lines 1-21), on an exact forward model.

A cycle starts the optimiser (`PlannerConfig.optimizer`: a fresh CMA-ES, the paper's, by
default) over the searched vector (the H x action_dim sequence, or K knots per sequence:
`prhea.optim.controls`), evaluates NG generations of NP sequences on the forward model, and
returns the best individual of all generations. Individual 0 of generation 1 is the previous
cycle's best, shifted by the steps executed, for every optimiser; an optimiser may carry more
from one cycle to the next (MPPI's and iCEM's shifted mean: `prhea.optim.base`).

p-RHEA (issue #3) plugs in through `Prior`: it replaces generation 1 by closed-loop policy
rollouts and adds gamma^L V(s_L) to the fitness; the loop itself is the same.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from prhea.config import MemoryBoundError, PlannerConfig, PlannerSettingsError
from prhea.optim import OPTIMIZERS, Carry, Problem, make_optimizer, paper_population_size
from prhea.optim.controls import Controls
from prhea.sim import ForwardModel, Rollout, SimState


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
    discounted, reward-scaled returns R_t for t < L (the value targets, Algorithm 1 line 18),
    and `final_obs` the observation of its last state s_L.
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
    final_obs: np.ndarray | None = None


def population_size(config: PlannerConfig, action_dim: int) -> int:
    """NP of a planner with `config` on a task of `action_dim` actions; refuses one below
    the optimiser's smallest, and an optimiser's elites (its default too) at or above it,
    which would select nothing.

    NP follows the sequence's H x action_dim whatever the parametrisation, so that knots
    search at the same simulator budget as per-step actions."""
    size = config.population_size or paper_population_size(config.horizon * action_dim)
    optimizer = OPTIMIZERS[config.optimizer]
    smallest = getattr(optimizer, "min_population_size", 2)
    if size < smallest:
        raise PlannerSettingsError(
            f"{config.optimizer} needs a population of at least {smallest}, got {size}"
        )
    elites = getattr(optimizer.Config(**config.optimizer_settings()), "elites", None)
    if elites is not None and elites >= size:
        raise PlannerSettingsError(
            f"elites ({elites}) must be below the population size ({size} here): with as "
            f"many elites as samples, {config.optimizer} selects nothing; raise the population "
            "size or lower the elites"
        )
    return size


@functools.cache
def candidates_per_cycle(config: PlannerConfig, action_dim: int) -> int:
    """The candidates a planner with `config` simulates in one cycle without a prior: the
    rows its optimiser asks for over NG generations (NG x NP, but fewer for iCEM, whose
    population shrinks). Counted by asking for them, with made-up fitness (no optimiser's
    population size depends on it), so that it is the schedule `Planner.plan` runs."""
    size = population_size(config, action_dim)
    controls = Controls(
        config.horizon,
        -np.ones(action_dim),
        np.ones(action_dim),
        config.knots,
        config.interpolation,
    )
    optimizer = make_optimizer(config.optimizer, **config.optimizer_settings())
    problem = Problem(
        controls.low,
        controls.high,
        size,
        sequence_length=controls.knots,
        generations=config.generations,
    )
    rng = np.random.default_rng(0)
    state, rows = optimizer.init(problem, {}), 0
    for _ in range(config.generations):
        solutions, state = optimizer.ask(state, rng)
        rows += len(solutions)
        state = optimizer.tell(state, solutions, -np.sum(solutions**2, axis=1))
    return rows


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
        horizon = config.horizon
        self.population_size = population_size(config, model.action_dim)
        # before anything of the sequence's size is allocated
        check_memory(
            config, model, (config.knots or horizon) * model.action_dim, self.population_size
        )
        self.controls = Controls(
            horizon, model.action_low, model.action_high, config.knots, config.interpolation
        )
        self.dim = self.controls.dim
        self.optimizer = make_optimizer(config.optimizer, **config.optimizer_settings())
        self.problem = Problem(
            self.controls.low,
            self.controls.high,
            self.population_size,
            sequence_length=self.controls.knots,
            generations=config.generations,
        )
        self.discount = config.gamma ** np.arange(horizon + 1)
        self._warm_start: np.ndarray | None = None
        self._best: np.ndarray | None = None
        self._carry: Carry = {}
        self._final = None  # the optimiser's state at the end of the last cycle
        # CMA-ES's small matrix products gain nothing from BLAS threads, whose spinning
        # steals the cores from the simulation threads (measured: Humanoid 0.45 -> 0.69).
        threadpool_limits(1, user_api="blas")

    def reset(self) -> None:
        """Forget the warm start and the optimiser's carry (a new episode)."""
        self._warm_start = self._best = self._final = None
        self._carry = {}

    def warm_start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The warm start for the next cycle and the last best vector (the optimiser's carry
        is in `state_arrays()`)."""
        return self._warm_start, self._best

    def set_warm_start(self, warm_start: np.ndarray | None, best: np.ndarray | None) -> None:
        self._warm_start, self._best = warm_start, best

    def state_arrays(self) -> dict[str, np.ndarray]:
        """What the next cycle starts from, for checkpoints: `warm_start` (the shifted best),
        `best` (the last best vector) and `carry/NAME` (the optimiser's shifted carry); an
        empty array stands for none."""
        arrays = {
            "warm_start": np.zeros(0) if self._warm_start is None else self._warm_start,
            "best": np.zeros(0) if self._best is None else self._best,
        }
        arrays.update({f"carry/{name}": value for name, value in self._carry.items()})
        return arrays

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore `state_arrays()` (a checkpoint without `carry/` arrays carries nothing)."""
        warm, best = arrays["warm_start"], arrays["best"]
        self._warm_start = warm if warm.size else None
        self._best = best if best.size else None
        self._carry = {
            name.removeprefix("carry/"): value
            for name, value in arrays.items()
            if name.startswith("carry/")
        }

    def advance(self, steps: int) -> None:
        """The env executed `steps` actions of the last plan: shift it into the warm start,
        and the optimiser's carry with it (`Controls.shift`).

        The freed tail is the middle of the action box, where CMA-ES's mean starts.
        """
        if self._best is None:
            return
        self._warm_start = self.controls.shift(self._best, steps)
        if self._final is not None:
            carry = self.optimizer.carry(self._final)
            self._carry = {name: self.controls.shift(v, steps) for name, v in carry.items()}

    def plan(self, state: SimState) -> PlanResult:
        """Algorithm 1, lines 1-21: the best sequence of NG generations from `state`."""
        started = time.perf_counter()
        cfg, optimizer = self.config, self.optimizer
        opt_state = optimizer.init(self.problem, self._carry)
        best: tuple[float, int, Rollout, np.ndarray, np.ndarray] | None = None
        sim_steps, sim_seconds = 0, 0.0
        for generation in range(cfg.generations):
            if generation == 0 and self.prior is not None:
                t0 = time.perf_counter()
                solutions, rollout, steps = self._policy_generation(state)
                asked = False
            else:
                injected = self._warm_start if generation == 0 else None
                solutions, opt_state = optimizer.ask(opt_state, self.rng, injected)
                actions = self.controls.actions(solutions)
                t0 = time.perf_counter()  # the simulation only, not the optimiser's ask
                rollout = self.model.simulate(state, actions)
                steps, asked = rollout.sim_steps, True
            sim_seconds += time.perf_counter() - t0
            sim_steps += steps
            fitness, final_value = self._fitness(rollout)
            opt_state = optimizer.tell(opt_state, solutions, fitness, asked=asked)
            i = int(np.argmax(np.where(np.isnan(fitness), -np.inf, fitness)))
            if best is None or fitness[i] > best[0]:
                # per step, the simulated actions (zero after a terminal step) are the best
                vector = rollout.actions[i].reshape(-1) if self.controls.per_step else solutions[i]
                best = (float(fitness[i]), i, rollout, final_value, vector)
        assert best is not None
        fitness_best, i, rollout, final_value, vector = best
        self._best = vector.copy()
        self._final = opt_state
        length = int(rollout.lengths[i])
        return PlanResult(
            actions=rollout.actions[i].copy(),
            rewards=rollout.rewards[i].copy(),
            returns=self.returns(rollout.rewards[i, :length], final_value[i]),
            length=length,
            terminated=bool(rollout.terminated[i]),
            fitness=fitness_best,
            sim_steps=sim_steps,
            sim_seconds=sim_seconds,
            wall_seconds=time.perf_counter() - started,
            final_obs=rollout.final_obs[i].copy(),
        )

    def _policy_generation(self, state: SimState) -> tuple[np.ndarray, Rollout, int]:
        """p-RHEA's generation 1 (Algorithm 1, line 4): its solutions (NP, D), their rollouts
        and the simulator steps spent. The optimiser is told them with `tell(..., asked=False)`.

        Individual 0 is the shifted previous best (where there is one), the rest are
        closed-loop policy rollouts. Per step, the rollouts' actions are the solutions. With
        knots, each rollout's actions over its L steps are fitted by least squares
        (`Controls.fit`) and the fitted sequence is simulated open loop, so that what the
        optimiser is told is what was simulated; the policy rollouts then only supply the
        actions to fit (they are not candidates themselves), and their steps are spent on
        top of the fitted sequences'.
        """
        warm = self._warm_start is not None
        policy = self.prior.first_generation(
            self.model, state, self.population_size - warm, self.config.horizon
        )
        steps = policy.sim_steps
        if self.controls.per_step:
            rollout = policy
        else:
            fitted = self.controls.fit(policy.actions, policy.lengths)
            rollout = self.model.simulate(state, self.controls.actions(fitted))
            steps += rollout.sim_steps
        if warm:
            best = self.model.simulate(state, self.controls.actions(self._warm_start[None]))
            rollout = _concatenate(best, rollout)
            steps += best.sim_steps
        if self.controls.per_step:
            return rollout.actions.reshape(self.population_size, -1), rollout, steps
        vectors = np.concatenate((self._warm_start[None], fitted)) if warm else fitted
        return vectors, rollout, steps

    def _fitness(self, rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
        """R_0 of each individual (Algorithm 1, lines 16-19) and its bootstrap term R_L."""
        cfg = self.config
        horizon = rollout.rewards.shape[1]
        returns = cfg.reward_scale * rollout.rewards @ self.discount[:horizon]
        final_value = np.zeros(len(returns))
        values = self.prior.value(rollout.final_obs) if self.prior is not None else None
        if values is not None:
            final_value = np.where(rollout.terminated, 0.0, values)
            # x 1.0 is exact: the paper's weight gives the paper's fitness to the bit
            returns = returns + self.discount[rollout.lengths] * (cfg.value_weight * final_value)
        return np.where(rollout.diverged, -np.inf, returns), final_value

    def returns(self, rewards: np.ndarray, final_value: float) -> np.ndarray:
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


def available_memory() -> int:
    """Bytes of memory available now without swapping: Linux's MemAvailable, which counts
    the page cache the kernel can reclaim (MemFree does not, and reads low on a machine that
    has run a while); elsewhere the free pages (`os.sysconf`). `PRHEA_MEMORY_LIMIT` (bytes)
    caps it, for a machine shared with other work."""
    available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    limit = os.environ.get(MEMORY_LIMIT_VARIABLE, "").strip()
    return min(available, int(limit)) if limit.isdigit() else available


MEMORY_LIMIT_VARIABLE = "PRHEA_MEMORY_LIMIT"


def memory_needed(
    config: PlannerConfig, model: ForwardModel, dim: int, population_size: int
) -> dict[str, int]:
    """Upper estimates of the bytes a planning cycle holds at once: the optimiser's state and
    update (CMA-ES: several D x D matrices) and the rollout buffers of one generation (NP x H
    steps, each with the task's recorded fields, the action, the reward, the observation and
    the per-step flags of `ForwardModel._run`)."""
    record = sum(int(np.size(v)) for v in model.read_record(model.env.data).values())
    per_step = 2 * record + 2 * model.action_dim + model.obs_dim + 16
    return {
        "optimizer": OPTIMIZERS[config.optimizer].memory_bytes(dim, population_size),
        "rollouts": 8 * population_size * config.horizon * per_step,
    }


def check_memory(
    config: PlannerConfig, model: ForwardModel, dim: int, population_size: int
) -> None:
    """Refuse, before any work, settings whose cycle would not fit in the free memory."""
    needed = memory_needed(config, model, dim, population_size)
    free = available_memory()
    if sum(needed.values()) > free:
        gb = {k: gibibytes(v) for k, v in needed.items()}
        raise MemoryBoundError(
            f"H={config.horizon}, NP={population_size} with {config.optimizer} needs about "
            f"{gibibytes(sum(needed.values()))} ({config.optimizer} state for D={dim}: "
            f"{gb['optimizer']}, rollout buffers: {gb['rollouts']}), more than the "
            f"{gibibytes(free)} free; lower the horizon or the population size, or plan over "
            "knots"
        )


def gibibytes(n: float) -> str:
    """Bytes as a person reads them: 1.5 GiB, and 3.2e+24 GiB for a number of 30 digits."""
    gib = n / 2**30
    return f"{gib:.1f} GiB" if gib < 1e6 else f"{gib:.2g} GiB"
