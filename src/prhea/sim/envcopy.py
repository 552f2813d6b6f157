"""The env-copy backend: any Gymnasium `MujocoEnv`, exact but slower.

Each thread owns a deep copy of the env; a sequence restores the start state into it with
`mj_copyData` and calls the env's own `step`, so any reward, termination and observation
(custom XML or class) is the env's own.
"""

from __future__ import annotations

import copy
import itertools
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from prhea.sim.mujoco import ForwardModel, SimState, run_workers
from prhea.sim.tasks import Record, Task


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

        run_workers(self._pool, work, self.threads)
        return new_states, rec

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
