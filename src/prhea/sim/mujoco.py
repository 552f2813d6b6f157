"""Forward models: an exact, multi-threaded copy of a Gymnasium MuJoCo env, and their types.

A forward model takes a captured state of the real env and a batch of N action sequences of H
env steps (each env step is `frame_skip` MuJoCo steps) and returns, per sequence and step, the
reward the env's `step()` would give, the terminal flag, and observations where asked.

This module holds the data types (`SimState`, `Rollout`), the capture and restore of the real
env's state, and the driver loop that the three backends share (`ForwardModel._run`). Each
backend is its own module; `prhea.sim.backends.make_forward_model` picks one:
- `prhea.sim.native.NativeModel`: the 8 paper tasks in the C kernel (`prhea/_native.c`).
- `prhea.sim.threaded.ThreadedModel`: the same tasks where the kernel is not built, Python
  threads calling `mj_step`, which releases the GIL.
- `prhea.sim.envcopy.EnvCopyModel`: any other Gymnasium `MujocoEnv` (custom XML or class):
  exact but slower; it calls the env's own `step` on per-thread copies of the env.

MuJoCo 4's `mjSTATE_FULLPHYSICS` no longer holds the constraint solver's warm start
(`qacc_warmstart`), which changes the solver's result in the last digits; a `SimState` carries
it beside the full physics state, so rollouts match `env.step` to round-off.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from prhea.mlp import GaussianMLPPolicy
from prhea.sim.tasks import PAPER_TASKS, Field, Record, Task
from prhea.sim.userenv import asset_deprecation, compiling, resolve_env_kwargs, unplannable

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS
MAX_THREADS = 256  # the native kernel's limit
MJ_MAXVAL = 1e10  # MuJoCo's mjMAXVAL: larger qpos/qvel/qacc values make it reset the data


class MuJoCoWarning(RuntimeWarning):
    """A warning of MuJoCo's, e.g. a diverged state that the planner simulated (and will
    not pick)."""


def _warn(message: str) -> None:
    if not asset_deprecation(message):
        warnings.warn(f"MuJoCo: {message.strip()}", MuJoCoWarning, stacklevel=1)


# Without a handler of its own, MuJoCo writes each warning to MUJOCO_LOG.TXT in the working
# directory and prints it on stdout; prhea turns them into Python warnings instead, unless the
# application has set a handler (the CLI prints them on stderr).
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(_warn)


class UnsupportedEnvError(ValueError):
    """The env cannot be simulated by prhea; the message lists what is supported."""


SUPPORTED = (
    "supported: " + ", ".join(PAPER_TASKS) + " (native), or any Gymnasium env whose unwrapped "
    "env is a gymnasium.envs.mujoco.MujocoEnv with a _get_obs() method (exact, slower)"
)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """`gymnasium.make(env_id)`, with one clear error for ids that prhea cannot plan on."""
    kwargs = resolve_env_kwargs(kwargs)
    # Gymnasium's own warnings (e.g. "out of date") are passed on only if the env is made:
    # a failure gets one line.
    with warnings.catch_warnings(record=True) as caught, compiling(env_id, kwargs):
        warnings.simplefilter("always")
        try:
            env = gym.make(env_id, **kwargs)
        except (gym.error.Error, ImportError) as exc:
            message = " ".join(str(exc).split())
            raise UnsupportedEnvError(
                f"unknown environment {env_id!r} ({message}); {SUPPORTED}"
            ) from None
        except Exception as exc:  # keyword arguments it does not take, or values it chokes on
            if not kwargs:
                raise
            given = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
            message = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise UnsupportedEnvError(f"cannot make {env_id} with {given} ({message})") from None
    for warning in caught:
        warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    if not isinstance(env.unwrapped, MujocoEnv):
        env.close()
        raise UnsupportedEnvError(f"{env_id!r} has no MuJoCo state; {SUPPORTED}")
    problem = unplannable(env, env_id, kwargs)
    if problem is not None:
        env.close()
        raise UnsupportedEnvError(problem)
    return env


def default_threads() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@dataclass(frozen=True)
class SimState:
    """A captured state of the real env: the planner starts every sequence from it.

    `physics` is `mj_getState(mjSTATE_FULLPHYSICS)`, `warmstart` is `qacc_warmstart`,
    `record` holds the task's quantities as the env's MjData has them (the "position before"
    of the first step and the observation at this state), and `snapshot` is a full MjData copy
    for the generic path.
    """

    physics: np.ndarray
    warmstart: np.ndarray
    record: Record
    snapshot: Any = None


@dataclass(frozen=True)
class Rollout:
    """Simulated outcome of N sequences of H env steps.

    `rewards[i, t]` is the env's reward for step t (0 after the sequence stopped);
    `lengths[i]` is L, the number of steps simulated up to and including the first terminal
    one; `terminated[i]` says s_L is terminal (including `diverged[i]`: a non-finite or
    diverged state, which the planner never picks); `final_obs[i]` is the observation of s_L;
    `obs[i, t]`, if recorded, the observation after step t.
    """

    actions: np.ndarray
    rewards: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    diverged: np.ndarray
    final_obs: np.ndarray
    obs: np.ndarray | None = None

    @property
    def sim_steps(self) -> int:
        return int(self.lengths.sum())


ActionSource = Callable[[int, int, np.ndarray, Record], np.ndarray]


class ForwardModel:
    """Batched, exact simulation of one Gymnasium MuJoCo env (see the module docstring)."""

    backend = ""  # set by each backend: "native", "threads" or "env-copy"

    def __init__(self, env: gym.Env, task: Task, threads: int | None = None) -> None:
        if threads is not None and not 1 <= threads <= MAX_THREADS:
            raise ValueError(f"threads must be between 1 and {MAX_THREADS}, got {threads}")
        self.env = env.unwrapped
        self.task = task
        self.model = self.env.model
        self.frame_skip = int(self.env.frame_skip)
        self.threads = threads or default_threads()
        self.action_low = np.asarray(self.env.action_space.low, dtype=np.float64)
        self.action_high = np.asarray(self.env.action_space.high, dtype=np.float64)
        self.action_dim = self.action_low.size
        self.obs_dim = int(np.prod(self.env.observation_space.shape))
        self.closed = False
        # A step is diverged if MuJoCo reset the simulation inside it (time went back).
        self._min_advance = float(self.env.dt) - 0.5 * float(self.model.opt.timestep)

    # -- capture -----------------------------------------------------------------------------
    def fields(self) -> tuple[Field, ...]:
        return (
            Field("time", "time"),
            Field("qpos", "qpos"),
            Field("qvel", "qvel"),
            *self.task.fields,
        )

    def read_record(self, data: Any) -> Record:
        return {f.name: np.array(f.read(data), dtype=np.float64) for f in self.fields()}

    def capture(self, data: Any) -> SimState:
        """Capture the real env's MjData (e.g. `env.unwrapped.data`) as a start state."""
        physics = np.empty(mujoco.mj_stateSize(self.model, FULLPHYSICS))
        mujoco.mj_getState(self.model, data, physics, FULLPHYSICS)
        return SimState(physics, np.array(data.qacc_warmstart), self.read_record(data))

    def restore(self, data: Any, state: SimState) -> None:
        """Put a captured state back into an env's MjData, so that its next `step` continues
        exactly: the full physics state, the warm start, and the quantities `step` reads
        before it simulates (e.g. Ant's main-body position)."""
        mujoco.mj_setState(self.model, data, state.physics, FULLPHYSICS)
        data.qacc_warmstart[:] = state.warmstart
        for field in self.task.fields:
            field.write(data, state.record[field.name])

    def observation(self, state: SimState) -> np.ndarray:
        return self.task.observation(state.record)

    def state_arrays(self, state: SimState) -> dict[str, np.ndarray]:
        """Named arrays that hold `state` whole, for a checkpoint (`state_from_arrays` reads
        them back): `physics`, `warmstart` and `record/<name>`."""
        arrays = {"physics": state.physics, "warmstart": state.warmstart}
        arrays.update({f"record/{k}": np.asarray(v) for k, v in state.record.items()})
        return arrays

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> SimState:
        """The state that `state_arrays` wrote (KeyError where one is missing)."""
        record = {
            k.removeprefix("record/"): v for k, v in arrays.items() if k.startswith("record/")
        }
        return SimState(arrays["physics"], arrays["warmstart"], record)

    # -- simulation --------------------------------------------------------------------------
    def simulate(self, start: SimState, actions: np.ndarray, record_obs: bool = False) -> Rollout:
        """Roll out open-loop action sequences `actions` (N, H, action_dim) from `start`."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3 or actions.shape[2] != self.action_dim:
            raise ValueError(
                f"actions must have shape (N, H, {self.action_dim}), got {actions.shape}"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions contain NaN or infinite values")
        n, horizon, _ = actions.shape

        def source(t: int, k: int, alive: np.ndarray, last: Record) -> np.ndarray:
            return actions[alive, t : t + k]

        return self._run(start, n, horizon, source, self._chunk(horizon), record_obs)

    def simulate_policy(
        self,
        start: SimState,
        policy: Callable[[np.ndarray], np.ndarray] | GaussianMLPPolicy,
        population: int,
        horizon: int,
        record_obs: bool = False,
    ) -> Rollout:
        """Closed-loop rollouts: at every step `policy(obs (n, obs_dim)) -> actions (n, A)`,
        or a `GaussianMLPPolicy`, which the native backend runs without leaving C."""
        if isinstance(policy, GaussianMLPPolicy):
            if policy.noise.shape != (population, horizon, self.action_dim):
                raise ValueError(
                    f"policy noise must have shape ({population}, {horizon}, "
                    f"{self.action_dim}), got {policy.noise.shape}"
                )
            if self._runs_policy(policy):
                return self._run(start, population, horizon, None, horizon, record_obs, policy)

        def source(t: int, k: int, alive: np.ndarray, last: Record) -> np.ndarray:
            obs = self.task.observation({key: v[alive] for key, v in last.items()})
            if isinstance(policy, GaussianMLPPolicy):
                noisy = policy.mean(obs) + policy.std * policy.noise[alive, t]
                actions = np.clip(noisy, self.action_low, self.action_high)
            else:
                actions = np.asarray(policy(obs), dtype=np.float64)
            if not np.all(np.isfinite(actions)):
                raise ValueError("policy returned NaN or infinite actions")
            return actions[:, None, :]

        return self._run(start, population, horizon, source, 1, record_obs)

    def _runs_policy(self, policy: GaussianMLPPolicy) -> bool:
        """Whether the backend evaluates `policy` itself (`_advance_policy`)."""
        return False

    def _chunk(self, horizon: int) -> int:
        """Env steps per backend call for open-loop sequences; backends stop sequences at
        their first terminal step themselves, so one call covers the whole horizon."""
        return horizon

    def _run(
        self,
        start: SimState,
        n: int,
        horizon: int,
        source: ActionSource | None,
        chunk: int,
        record_obs: bool,
        policy: GaussianMLPPolicy | None = None,
    ) -> Rollout:
        if n < 1 or horizon < 1:
            raise ValueError(f"need at least one sequence of one step, got N={n}, H={horizon}")
        if self.closed:
            raise RuntimeError("this forward model was closed")
        task = self.task
        actions = np.zeros((n, horizon, self.action_dim))
        rewards = np.zeros((n, horizon))
        lengths = np.zeros(n, dtype=np.int64)
        stopped = np.zeros(n, dtype=bool)
        diverged = np.zeros(n, dtype=bool)
        obs = np.zeros((n, horizon, self.obs_dim)) if record_obs else None
        last = {key: np.repeat(v[None], n, axis=0) for key, v in start.record.items()}
        before = task.position(last)
        states = self._initial_states(start, n)
        # MuJoCo resets a state with values beyond mjMAXVAL; a reset at time 0 leaves no trace
        # in the time, so such a start is marked here.
        start_diverged = not np.all(np.abs(start.physics) < MJ_MAXVAL)
        alive = np.arange(n)
        t = 0
        while t < horizon and alive.size:
            k = min(chunk, horizon - t)
            if policy is None:
                a = source(t, k, alive, last)
                new_states, rec = self._advance(self._take(states, alive), a)
            else:  # the backend computes the actions (`_advance_policy`)
                rows = {key: v[alive] for key, v in last.items()}
                new_states, rec, a = self._advance_policy(
                    self._take(states, alive), policy, policy.noise[alive, t : t + k], rows
                )
            actions[alive, t : t + k] = a
            self._put(states, alive, new_states)

            position = task.position(rec)
            prev_position = np.concatenate((before[alive][:, None], position[:, :-1]), axis=1)
            r = task.reward(rec, prev_position, a)
            prev_time = np.concatenate((last["time"][alive][:, None], rec["time"][:, :-1]), axis=1)
            bad = (rec["time"] - prev_time < self._min_advance) | ~self._finite(rec, r)
            if t == 0:
                bad[:, 0] |= start_diverged
            end = task.terminated(rec) | bad

            stop = end.any(axis=1)
            steps = np.where(stop, end.argmax(axis=1) + 1, k)
            valid = np.arange(k)[None, :] < steps[:, None]
            if policy is not None and not np.all(np.isfinite(a[valid])):
                raise ValueError("policy returned NaN or infinite actions")
            rewards[alive, t : t + k] = np.where(valid, r, 0.0)
            if obs is not None:
                obs[alive, t : t + k] = np.where(valid[..., None], task.observation(rec), 0.0)
            rows, last_step = np.arange(alive.size), steps - 1
            for key in last:
                last[key][alive] = rec[key][rows, last_step]
            before[alive] = position[rows, last_step]
            lengths[alive] += steps
            stopped[alive] = stop
            diverged[alive] = bad[rows, last_step]
            alive = alive[~stop]
            t += k

        return Rollout(
            actions=actions,
            rewards=rewards,
            lengths=lengths,
            terminated=stopped,
            diverged=diverged,
            final_obs=task.observation(last),
            obs=obs,
        )

    def _finite(self, rec: Record, rewards: np.ndarray) -> np.ndarray:
        finite = np.isfinite(rewards)
        for key in ("qpos", "qvel"):
            finite &= np.all(np.isfinite(rec[key]), axis=-1)
        return finite

    # -- backend -----------------------------------------------------------------------------
    def _initial_states(self, start: SimState, n: int) -> Any:
        return (
            np.repeat(start.physics[None], n, axis=0),
            np.repeat(start.warmstart[None], n, axis=0),
        )

    @staticmethod
    def _take(states: Any, idx: np.ndarray) -> Any:
        return tuple(s[idx] for s in states)

    @staticmethod
    def _put(states: Any, idx: np.ndarray, values: Any) -> None:
        for s, v in zip(states, values, strict=True):
            s[idx] = v

    def _advance(self, states: Any, actions: np.ndarray) -> tuple[Any, Record]:
        """Simulate k env steps of m sequences: new states and the record after each step."""
        raise NotImplementedError

    def _advance_policy(
        self, states: Any, policy: GaussianMLPPolicy, noise: np.ndarray, last: Record
    ) -> tuple[Any, Record, np.ndarray]:
        """Like `_advance`, with the actions computed by the backend from the policy: new
        states, the record, and the actions (m, k, A)."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the thread pool; a closed model refuses to simulate."""
        self.closed = True


def run_workers(pool: ThreadPoolExecutor | None, work: Callable[[int], None], n: int) -> None:
    """`work(worker)` for workers 0..n-1 on `pool` (on this thread where there is none)."""
    if pool is None:
        work(0)
    else:
        for future in [pool.submit(work, w) for w in range(n)]:
            future.result()
