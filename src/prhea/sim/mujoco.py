"""Forward models: an exact, native, multi-threaded copy of a Gymnasium MuJoCo env.

A forward model takes a captured state of the real env and a batch of N action sequences of H
env steps (each env step is `frame_skip` MuJoCo steps) and returns, per sequence and step, the
reward the env's `step()` would give, the terminal flag, and observations where asked.

Three backends share one driver loop (`ForwardModel._run`):
- `NativeModel`: the 8 paper tasks. A C kernel (`prhea/_native.c`) steps whole batches on a
  persistent thread pool, one MjData per thread, and stops each sequence at its first step
  outside the task's healthy ranges; rewards are computed vectorised from the recorded
  fields. Closed-loop rollouts of a `GaussianMLPPolicy` (p-RHEA's generation 1) run in the
  kernel too: it builds each observation from the recorded fields and evaluates the MLP.
- `ThreadedModel`: the same tasks where the kernel is not built. Python threads call
  `mj_step`, which releases the GIL, one MjData each.
- `EnvCopyModel`: any other Gymnasium `MujocoEnv` (custom XML or class): exact but slower; it
  calls the env's own `step` on per-thread copies of the env, restored with `mj_copyData`.

MuJoCo 4's `mjSTATE_FULLPHYSICS` no longer holds the constraint solver's warm start
(`qacc_warmstart`), which changes the solver's result in the last digits; a `SimState` carries
it beside the full physics state, so rollouts match `env.step` to round-off.
"""

from __future__ import annotations

import copy
import ctypes
import itertools
import os
import warnings
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from prhea.sim import native
from prhea.sim.tasks import PAPER_TASKS, Field, Record, Task, native_task

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS
MAX_THREADS = 256  # the native kernel's limit
MJ_MAXVAL = 1e10  # MuJoCo's mjMAXVAL: larger qpos/qvel/qacc values make it reset the data


class UnsupportedEnvError(ValueError):
    """The env cannot be simulated by prhea; the message lists what is supported."""


SUPPORTED = (
    "supported: " + ", ".join(PAPER_TASKS) + " (native), or any Gymnasium env whose unwrapped "
    "env is a gymnasium.envs.mujoco.MujocoEnv (exact, slower)"
)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """`gymnasium.make(env_id)`, with one clear error for ids that prhea cannot plan on."""
    # Gymnasium's own warnings (e.g. "out of date") are passed on only if the env is made:
    # a failure gets one line.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = gym.make(env_id, **kwargs)
        except (gym.error.Error, ImportError) as exc:
            message = " ".join(str(exc).split())
            raise UnsupportedEnvError(
                f"unknown environment {env_id!r} ({message}); {SUPPORTED}"
            ) from None
    for warning in caught:
        warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    if not isinstance(env.unwrapped, MujocoEnv):
        env.close()
        raise UnsupportedEnvError(f"{env_id!r} has no MuJoCo state; {SUPPORTED}")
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


@dataclass(frozen=True)
class GaussianMLPPolicy:
    """A closed-loop policy that the native kernel evaluates itself (p-RHEA's generation 1).

    Sequence i's action at step t is clip(mu(o_t) + std * noise[i, t], low, high), where o_t
    is the observation of the state before the step and mu a leaky-ReLU MLP given as
    `layers` = ((W1, b1), (W2, b2), (W3, b3)), W row-major (inputs, outputs); `noise` holds
    (N, H, action_dim) standard normal draws.
    """

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    std: np.ndarray
    noise: np.ndarray
    leak: float

    def mean(self, obs: np.ndarray) -> np.ndarray:
        return mlp_forward(self.layers, obs, self.leak)


def mlp_forward(
    layers: tuple[tuple[np.ndarray, np.ndarray], ...], x: np.ndarray, leak: float
) -> np.ndarray:
    """A leaky-ReLU MLP in numpy: `layers` = ((W1, b1), ...), a leaky ReLU after all but the
    last. `GaussianMLPPolicy`'s Python path and `nets.NumpyNets` both evaluate through it."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.where(x > 0, x, leak * x)
    return x


class ForwardModel:
    """Batched, exact simulation of one Gymnasium MuJoCo env (see the module docstring)."""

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
        """Stop the thread pool."""


class ThreadedModel(ForwardModel):
    """Python threads calling `mj_step` (GIL released), for tasks reading derived quantities."""

    def __init__(self, env: gym.Env, task: Task, threads: int | None = None) -> None:
        super().__init__(env, task, threads)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.threads)]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._fields = self.fields()

    def _empty_record(self, m: int, k: int) -> Record:
        # Zeros, not garbage: steps after an early stop are never read, but must be finite.
        probe = self.read_record(self._datas[0])
        return {key: np.zeros((m, k, *v.shape)) for key, v in probe.items()}

    def _advance(self, states: Any, actions: np.ndarray) -> tuple[Any, Record]:
        physics, warmstart = states
        m, k, _ = actions.shape
        rec = self._empty_record(m, k)
        new_physics, new_warmstart = np.empty_like(physics), np.empty_like(warmstart)
        model, fs, rne = self.model, self.frame_skip, self.task.needs_rne_post
        outputs = [(f, rec[f.name]) for f in self._fields]
        terminated = self.task.terminated

        # Sequences are handed out one at a time: early stops make their costs uneven.
        next_sequence = itertools.count().__next__

        def work(worker: int) -> None:
            d = self._datas[worker]
            while (i := next_sequence()) < m:
                mujoco.mj_setState(model, d, physics[i], FULLPHYSICS)
                d.qacc_warmstart[:] = warmstart[i]
                for t in range(k):
                    d.ctrl[:] = actions[i, t]
                    mujoco.mj_step(model, d, fs)
                    if rne:
                        mujoco.mj_rnePostConstraint(model, d)
                    for field, out in outputs:
                        out[i, t] = field.read(d)
                    # Stop a sequence at its first terminal step; `_run` finds the same step.
                    if terminated({f.name: out[i, t] for f, out in outputs}):
                        break
                mujoco.mj_getState(model, d, new_physics[i], FULLPHYSICS)
                new_warmstart[i] = d.qacc_warmstart

        _run_workers(self._pool, work, self.threads)
        return (new_physics, new_warmstart), rec

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


class NativeModel(ForwardModel):
    """The native kernel (`prhea/_native.c`): whole batches in C threads, no Python per step.

    Each thread owns an MjData; the kernel restores state and warm start, steps, runs
    `mj_rnePostConstraint` where the task reads `cfrc_ext`, copies the task's fields, and stops
    a sequence at its first step outside the task's healthy ranges.
    """

    def __init__(
        self, env: gym.Env, task: Task, kernel: native.Kernel, threads: int | None
    ) -> None:
        super().__init__(env, task, threads)
        self.kernel = kernel
        m = self.model
        self._datas = [mujoco.MjData(m) for _ in range(self.threads)]
        self._nstate = mujoco.mj_stateSize(m, FULLPHYSICS)
        fields = self.fields()[1:]  # the kernel reads time with mj_getState
        views = [[np.asarray(f.read(d)) for f in fields] for d in self._datas]
        self._layout: list[tuple[str, tuple[int, ...], int, int]] = [("time", (), 0, 1)]
        column = 1
        for field, view in zip(fields, views[0], strict=True):
            self._layout.append((field.name, view.shape, column, view.size))
            column += view.size
        self._width = column
        self._field_len = np.array([v.size for v in views[0]], dtype=np.int64)
        self._field_ptr = _addresses([native.field_address(v) for row in views for v in row])
        self._data_ptr = _addresses([d._address for d in self._datas])
        self._ctrl_ptr = _addresses([native.field_address(d.ctrl) for d in self._datas])
        self._warm_ptr = _addresses([native.field_address(d.qacc_warmstart) for d in self._datas])
        self._ranges = self._range_columns()
        self._obs_program = self._observation_program()
        self._job_template = self._job()
        pool = kernel.pool_create(self.threads)
        if not pool:
            raise RuntimeError("the native kernel could not allocate its thread pool")
        self._pool = pool
        # The pool's threads end with this model, closed or not.
        self._finalizer = weakref.finalize(self, kernel.pool_destroy, pool)

    def _range_columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The task's healthy ranges as (column, low, high, closed) of record columns."""
        columns: list[tuple[int, float, float, int]] = []
        if self.task.terminates:
            where = {name: (start, size) for name, _, start, size in self._layout}
            for healthy_range in self.task.ranges:
                start, size = where[healthy_range.field]
                for index in np.atleast_1d(np.arange(size)[healthy_range.index]):
                    columns.append(
                        (start + int(index), healthy_range.low, healthy_range.high,
                         int(healthy_range.closed))
                    )  # fmt: skip
        col, low, high, closed = zip(*columns, strict=True) if columns else ((), (), (), ())
        return (
            np.array(col, dtype=np.int32),
            np.array(low, dtype=np.float64),
            np.array(high, dtype=np.float64),
            np.array(closed, dtype=np.int32),
        )

    def _record_rows(self, rows: np.ndarray) -> Record:
        """Record rows (..., width) of the kernel as a record."""
        lead = rows.shape[:-1]
        return {
            name: rows[..., start : start + size].reshape(*lead, *shape)
            for name, shape, start, size in self._layout
        }

    def _observation_program(self) -> tuple[np.ndarray, ...] | None:
        """The task's observation as one operation per element on one record column (copy,
        sin, cos or clip; see `_native.c`), for closed-loop rollouts in the kernel.

        Found by probing `task.observation` and checked on random rows; None where the
        observation is not of that form (the rollouts then call the policy from Python).
        """
        width, rng = self._width, np.random.default_rng(0)

        def observe(rows: np.ndarray) -> np.ndarray:
            return self.task.observation(self._record_rows(rows))

        base = rng.uniform(-0.9, 0.9, width)
        nudged = np.repeat(base[None], width, axis=0)
        nudged[np.arange(width), np.arange(width)] += 0.37
        depends = observe(nudged) != observe(base[None])  # (column, obs element)
        if not np.all(depends.sum(axis=0) == 1):
            return None
        column = depends.argmax(axis=0).astype(np.int32)
        # every element depends on one column only: rows of one value give op(value)
        probes = np.array([-1e6, -25.0, -3.1, -1.0, -0.3, 0.0, 0.2, 0.9, 2.7, 25.0, 1e6])
        seen = observe(np.repeat(probes[:, None], width, axis=1))  # (probe, obs element)
        op = np.full(self.obs_dim, -1, dtype=np.int32)
        low, high = np.full(self.obs_dim, -np.inf), np.full(self.obs_dim, np.inf)
        for o in range(self.obs_dim):
            y = seen[:, o]
            if np.array_equal(y, probes):
                op[o] = native.OBS_COPY
            elif np.array_equal(y, np.sin(probes)):
                op[o] = native.OBS_SIN
            elif np.array_equal(y, np.cos(probes)):
                op[o] = native.OBS_COS
            elif np.array_equal(y, np.clip(probes, y[0], y[-1])):
                op[o], low[o], high[o] = native.OBS_CLIP, y[0], y[-1]
            else:
                return None
        rows = rng.uniform(-30.0, 30.0, (64, width))
        values = rows[:, column]
        ops = {
            native.OBS_COPY: values,
            native.OBS_SIN: np.sin(values),
            native.OBS_COS: np.cos(values),
            native.OBS_CLIP: np.clip(values, low, high),
        }
        expected = np.select([op == key for key in ops], list(ops.values()))
        if not np.array_equal(observe(rows), expected):
            return None
        return column, op, low, high

    def _runs_policy(self, policy: GaussianMLPPolicy) -> bool:
        # the kernel writes the policy's actions as the controls
        fits = self._obs_program is not None and self.model.nu == self.action_dim
        return fits and len(policy.layers) == 3

    def _job(self) -> native.Job:
        """The kernel's job with everything that does not change between calls."""
        kernel, (col, low, high, closed) = self.kernel, self._ranges  # arrays kept by self
        return native.Job(
            step=kernel.mj_step,
            set_state=kernel.mj_set_state,
            get_state=kernel.mj_get_state,
            rne_post=kernel.mj_rne_post if self.task.needs_rne_post else None,
            model=self.model._address,
            state_spec=FULLPHYSICS.value,
            nstate=self._nstate,
            nv=self.model.nv,
            nu=self.model.nu,
            frame_skip=self.frame_skip,
            width=self._width,
            nfields=len(self._field_len),
            field_len=self._field_len.ctypes.data,
            nranges=len(col),
            range_col=col.ctypes.data,
            range_lo=low.ctypes.data,
            range_hi=high.ctypes.data,
            range_closed=closed.ctypes.data,
            nthread=self.threads,
            datas=ctypes.addressof(self._data_ptr),
            ctrl_ptr=ctypes.addressof(self._ctrl_ptr),
            warm_ptr=ctypes.addressof(self._warm_ptr),
            field_ptr=ctypes.addressof(self._field_ptr),
        )

    def _advance(self, states: Any, actions: np.ndarray) -> tuple[Any, Record]:
        control = np.ascontiguousarray(actions, dtype=np.float64)
        return self._kernel_run(states, control, None)

    def _advance_policy(
        self, states: Any, policy: GaussianMLPPolicy, noise: np.ndarray, last: Record
    ) -> tuple[Any, Record, np.ndarray]:
        m, k, _ = noise.shape
        record_in = np.empty((m, self._width))
        for name, _, start, size in self._layout:
            record_in[:, start : start + size] = np.reshape(last[name], (m, size))
        column, op, low, high = self._obs_program
        # the arrays the kernel reads are locals: alive until the call has returned
        weights = {
            name: np.ascontiguousarray(array, dtype=np.float64)
            for name, array in zip(
                ("w1", "b1", "w2", "b2", "w3", "b3"), itertools.chain(*policy.layers), strict=True
            )
        }
        sizes = (self.obs_dim, weights["w1"].shape[-1], weights["w2"].shape[-1], self.action_dim)
        for i in range(3):
            w, b = weights[f"w{i + 1}"], weights[f"b{i + 1}"]
            if w.shape != sizes[i : i + 2] or b.shape != sizes[i + 1 : i + 2]:
                raise ValueError(
                    f"the policy's layer {i + 1} has shapes {w.shape} and {b.shape}, expected "
                    f"{sizes[i : i + 2]} and {sizes[i + 1 : i + 2]}"
                )
        hidden1, hidden2 = sizes[1], sizes[2]
        noise = np.ascontiguousarray(noise, dtype=np.float64)
        std = np.ascontiguousarray(np.broadcast_to(policy.std, (self.action_dim,)), np.float64)
        scratch = np.empty(self.threads * (self.obs_dim + hidden1 + hidden2))
        spec = native.Policy(
            obs_dim=self.obs_dim,
            hidden1=hidden1,
            hidden2=hidden2,
            action_dim=self.action_dim,
            obs_column=column.ctypes.data,
            obs_op=op.ctypes.data,
            obs_low=low.ctypes.data,
            obs_high=high.ctypes.data,
            **{name: array.ctypes.data for name, array in weights.items()},
            std=std.ctypes.data,
            low=self.action_low.ctypes.data,
            high=self.action_high.ctypes.data,
            leak=policy.leak,
            noise=noise.ctypes.data,
            record_in=record_in.ctypes.data,
            scratch=scratch.ctypes.data,
        )
        control = np.zeros((m, k, self.action_dim))
        new_states, rec = self._kernel_run(states, control, spec)
        return new_states, rec, control

    def _kernel_run(
        self, states: Any, control: np.ndarray, policy: native.Policy | None
    ) -> tuple[Any, Record]:
        """One kernel call: `control` (m, k, A) is read, or written by `policy`."""
        physics = np.ascontiguousarray(states[0], dtype=np.float64)
        warmstart = np.ascontiguousarray(states[1], dtype=np.float64)
        m, k, _ = control.shape
        physics_out, warm_out = np.empty_like(physics), np.empty_like(warmstart)
        # Zeros, not garbage: rows after an early stop are never read, but must be finite.
        record = np.zeros((m, k, self._width))
        steps = np.zeros(m, dtype=np.int32)
        job = self._job_template
        job.m, job.k = m, k
        job.physics_in, job.warm_in = physics.ctypes.data, warmstart.ctypes.data
        job.ctrl, job.record, job.steps = control.ctypes.data, record.ctypes.data, steps.ctypes.data
        job.physics_out, job.warm_out = physics_out.ctypes.data, warm_out.ctypes.data
        job.policy = None if policy is None else ctypes.addressof(policy)
        if self._pool is None:
            raise RuntimeError("this forward model was closed")
        self.kernel.pool_run(self._pool, ctypes.byref(job))
        return (physics_out, warm_out), self._record_rows(record)

    def close(self) -> None:
        self._finalizer()
        self._pool = None


def _addresses(values: list[int]) -> ctypes.Array:
    return (ctypes.c_void_p * len(values))(*values)


class _GenericTask(Task):
    """The env's own `step` computes everything; its outputs are the record."""

    def position(self, rec: Record) -> np.ndarray:
        return np.zeros((*rec["time"].shape, 1))

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return rec["reward"]

    def terminated(self, rec: Record) -> np.ndarray:
        return rec["terminated"] > 0.5

    def observation(self, rec: Record) -> np.ndarray:
        return rec["obs"]


class EnvCopyModel(ForwardModel):
    """Exact path for any `MujocoEnv`: its own `step` on per-thread deep copies of the env."""

    def __init__(self, env: gym.Env, threads: int | None = None) -> None:
        super().__init__(env, _GenericTask(env.unwrapped), threads)
        self._envs = [copy.deepcopy(self.env) for _ in range(self.threads)]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def capture(self, data: Any) -> SimState:
        base = super().capture(data)
        record = {
            "time": np.array(data.time),
            "qpos": np.array(data.qpos),
            "qvel": np.array(data.qvel),
            "obs": self._observe(data),
            "reward": np.array(0.0),
            "terminated": np.array(0.0),
        }
        return SimState(base.physics, base.warmstart, record, copy.copy(data))

    def _observe(self, data: Any) -> np.ndarray:
        probe = self._envs[0]
        mujoco.mj_copyData(probe.data, probe.model, data)
        return np.asarray(probe._get_obs(), dtype=np.float64).ravel()

    def _initial_states(self, start: SimState, n: int) -> Any:
        snapshots = np.empty(n, dtype=object)
        for i in range(n):
            snapshots[i] = start.snapshot
        return snapshots

    @staticmethod
    def _take(states: Any, idx: np.ndarray) -> Any:
        return states[idx]

    @staticmethod
    def _put(states: Any, idx: np.ndarray, values: Any) -> None:
        states[idx] = values

    def _advance(self, states: Any, actions: np.ndarray) -> tuple[Any, Record]:
        m, k, _ = actions.shape
        rec = {
            "time": np.empty((m, k)),
            "qpos": np.empty((m, k, self.model.nq)),
            "qvel": np.empty((m, k, self.model.nv)),
            "obs": np.empty((m, k, self.obs_dim)),
            "reward": np.empty((m, k)),
            "terminated": np.empty((m, k)),
        }
        new_states = np.empty(m, dtype=object)

        next_sequence = itertools.count().__next__

        def work(worker: int) -> None:
            env = self._envs[worker]
            while (i := next_sequence()) < m:
                mujoco.mj_copyData(env.data, env.model, states[i])
                for t in range(k):
                    observation, reward, terminated, _, _ = env.step(actions[i, t])
                    rec["obs"][i, t] = np.asarray(observation).ravel()
                    rec["reward"][i, t] = reward
                    rec["terminated"][i, t] = terminated
                    rec["time"][i, t] = env.data.time
                    rec["qpos"][i, t] = env.data.qpos
                    rec["qvel"][i, t] = env.data.qvel
                new_states[i] = copy.copy(env.data)

        _run_workers(self._pool, work, self.threads)
        return new_states, rec

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


def _run_workers(pool: ThreadPoolExecutor | None, work: Callable[[int], None], n: int) -> None:
    if pool is None:
        work(0)
    else:
        for future in [pool.submit(work, w) for w in range(n)]:
            future.result()


BACKENDS = ("auto", "native", "threads", "env-copy")


def make_forward_model(
    env: gym.Env, threads: int | None = None, backend: str = "auto"
) -> ForwardModel:
    """The forward model for `env`: by default the fastest exact one.

    `backend` forces one: "native" (the C kernel, for the 8 paper tasks), "threads" (Python
    threads calling mj_step, the fallback where the kernel is not built) or "env-copy" (any
    MujocoEnv, through the env's own step).
    """
    unwrapped = getattr(env, "unwrapped", env)
    if not isinstance(unwrapped, MujocoEnv):
        raise UnsupportedEnvError(f"{type(unwrapped).__name__} has no MuJoCo state; {SUPPORTED}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    task = native_task(unwrapped)
    if backend == "env-copy" or task is None:
        if backend not in ("auto", "env-copy"):
            raise UnsupportedEnvError(f"backend {backend!r} needs a native task; {SUPPORTED}")
        return EnvCopyModel(env, threads)
    kernel = native.load() if backend in ("auto", "native") else None
    if kernel is not None:
        return NativeModel(env, task, kernel, threads)
    if backend == "native":
        raise UnsupportedEnvError(
            "the native kernel is not built (reinstall prhea with a C compiler)"
        )
    return ThreadedModel(env, task, threads)
