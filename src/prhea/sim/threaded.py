"""The Python-threads backend: the 8 paper tasks where the native kernel is not built.

Python threads call `mj_step`, which releases the GIL, one MjData each, and the task's
quantities are read after every env step; a sequence stops at its first terminal step, as in
the kernel. Exact, and slower than the kernel by the Python work per step.
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from prhea.sim.mujoco import FULLPHYSICS, ForwardModel, run_workers
from prhea.sim.tasks import Record, Task


class ThreadedModel(ForwardModel):
    """Python threads calling `mj_step` (GIL released), for tasks reading derived quantities."""

    backend = "threads"  # what `--backend` calls it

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

        run_workers(self._pool, work, self.threads)
        return (new_physics, new_warmstart), rec

    def close(self) -> None:
        super().close()
        if self._pool is not None:
            self._pool.shutdown()
