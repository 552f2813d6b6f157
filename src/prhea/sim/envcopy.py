"""The env-copy backend: any Gymnasium `MujocoEnv`, exact but slower.

Each sequence slot owns a deep copy of the env, made once and reused by every call: a call
copies the start state into the first N copies' MjData with `mj_copyData` (3 us for a small
model; a new MjData allocates the model's whole arena, 0.8 ms for a one-joint model) and the
threads call each copy's own `step`, so any reward, termination and observation (custom XML
or class) is the env's own, and a sequence's state stays in its copy between calls.

A captured state is a whole copy of the env's MjData: an env's `step` may read any quantity
MuJoCo derived in the step before (Reacher's reward reads body positions, `xpos`, computed
before the last integration), which the full physics state does not hold. A checkpoint keeps
every MjData array whose size the model fixes (`data/<name>`), which is all that `mj_step`
and a Python `step` can read before simulating; the constraint arrays, sized per step, are
recomputed by `mj_step`. Attributes of an env class of its own (counters kept in Python) are
not part of the state. The observation of a captured state, which the policy prior reads, is
the env's `_get_obs()`, as Gymnasium's MuJoCo envs define it; an env class without one is
refused.
"""

from __future__ import annotations

import copy
import itertools
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from prhea.sim.mujoco import (
    FULLPHYSICS,
    ForwardModel,
    SimState,
    UnsupportedEnvError,
    run_workers,
)
from prhea.sim.tasks import Record, Task


def fixed_size_fields(model: Any) -> tuple[str, ...]:
    """The MjData arrays whose size the model fixes: those a fresh MjData already has. (The
    ones sized per step, the contacts' and constraints', are empty in a fresh MjData.)"""
    fresh = mujoco.MjData(model)
    names = []
    for name in dir(fresh):
        if name.startswith("_"):
            continue
        value = getattr(fresh, name, None)
        if isinstance(value, np.ndarray) and value.size and value.dtype.kind in "fiub":
            names.append(name)
    return tuple(names)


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

    backend = "env-copy"  # what `--backend` calls it

    def __init__(self, env: gym.Env, threads: int | None = None) -> None:
        if not callable(getattr(env.unwrapped, "_get_obs", None)):
            # the observation of a captured state (the policy prior's input) is the env's own
            raise UnsupportedEnvError(
                f"{env.spec.id if env.spec else type(env.unwrapped).__name__}: its env class "
                f"{type(env.unwrapped).__name__} has no _get_obs() method; prhea reads the "
                "observation of a simulated state with it, as Gymnasium's MuJoCo envs define "
                "it (return the observation that step() and reset_model() return)"
            )
        super().__init__(env, _GenericTask(env.unwrapped), threads)
        self._probe = copy.deepcopy(self.env)  # reads observations of captured states
        self._copies: list[Any] = []  # one env per sequence slot, grown on demand
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._data_fields = fixed_size_fields(self.model)

    def restore(self, data: Any, state: SimState) -> None:
        """Put a captured state back into an env's MjData: the whole MjData copy."""
        if state.snapshot is None:
            raise ValueError("an env-copy state needs its MjData snapshot")
        mujoco.mj_copyData(data, self.model, state.snapshot)

    def state_arrays(self, state: SimState) -> dict[str, np.ndarray]:
        arrays = super().state_arrays(state)
        for name in self._data_fields:
            arrays[f"data/{name}"] = np.array(getattr(state.snapshot, name))
        return arrays

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> SimState:
        base = super().state_from_arrays(arrays)
        snapshot = mujoco.MjData(self.model)
        mujoco.mj_setState(self.model, snapshot, base.physics, FULLPHYSICS)
        for name in self._data_fields:
            target, saved = getattr(snapshot, name), arrays[f"data/{name}"]
            if saved.shape != target.shape or saved.dtype != target.dtype:
                raise ValueError(f"data/{name} has shape {saved.shape}, this model {target.shape}")
            target[...] = saved
        snapshot.qacc_warmstart[:] = base.warmstart
        return SimState(base.physics, base.warmstart, base.record, snapshot)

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
        probe = self._probe
        mujoco.mj_copyData(probe.data, probe.model, data)
        return np.asarray(probe._get_obs(), dtype=np.float64).ravel()

    def _initial_states(self, start: SimState, n: int) -> Any:
        """The first n env copies, each holding `start`: a sequence's state is its copy."""
        while len(self._copies) < n:
            self._copies.append(copy.deepcopy(self._probe))
        envs = np.empty(n, dtype=object)
        for i in range(n):
            mujoco.mj_copyData(self._copies[i].data, self.model, start.snapshot)
            envs[i] = self._copies[i]
        return envs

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
        next_sequence = itertools.count().__next__

        def work(worker: int) -> None:
            while (i := next_sequence()) < m:
                env = states[i]
                for t in range(k):
                    observation, reward, terminated, _, _ = self._step(env, actions[i, t])
                    rec["obs"][i, t] = np.asarray(observation).ravel()
                    rec["reward"][i, t] = reward
                    rec["terminated"][i, t] = terminated
                    rec["time"][i, t] = env.data.time
                    rec["qpos"][i, t] = env.data.qpos
                    rec["qvel"][i, t] = env.data.qvel

        run_workers(self._pool, work, self.threads)
        return states, rec

    def _step(self, env: Any, action: np.ndarray) -> tuple:
        """The copy's own `step`; its failure is the env's, said in one line."""
        try:
            return env.step(action)
        except Exception as exc:
            name = self.env.spec.id if self.env.spec else type(self.env).__name__
            message = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise UnsupportedEnvError(
                f"{name}: its step() failed on prhea's copy of the env ({message}); a copy "
                "carries the MjData state only, not Python attributes that reset() or step() "
                "keep (a step counter, say)"
            ) from None

    def close(self) -> None:
        super().close()
        if self._pool is not None:
            self._pool.shutdown()
