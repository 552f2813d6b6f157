"""The native backend: the 8 paper tasks in the C kernel (`prhea/_native.c`), through ctypes.

The kernel steps whole batches in POSIX threads with no Python in the loop, one MjData per
thread, stops each sequence at its first step outside the task's healthy ranges, and records
the MjData fields the task reads; rewards are then computed vectorised from the record.
Closed-loop rollouts of a `GaussianMLPPolicy` (p-RHEA's generation 1) run in the kernel too:
it builds each observation from the record (`prhea.sim.obsprogram`) and evaluates the MLP.

`Job` and `Policy` mirror the kernel's structs; `load()` checks their sizes against the
library's (`prhea.kernel`). The MuJoCo functions the kernel calls are looked up in the
libmujoco that the `mujoco` package loaded, so both share one MuJoCo.
"""

from __future__ import annotations

import ctypes
import itertools
import warnings
import weakref
from functools import cache
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from prhea import kernel as native_library
from prhea.mlp import GaussianMLPPolicy
from prhea.sim.mujoco import FULLPHYSICS, ForwardModel
from prhea.sim.obsprogram import ObservationProgram, compile_observation
from prhea.sim.tasks import Record, Task


class Job(ctypes.Structure):
    """Mirror of `prhea_job` in `_native.c`."""

    _fields_ = [
        ("step", ctypes.c_void_p),
        ("set_state", ctypes.c_void_p),
        ("get_state", ctypes.c_void_p),
        ("rne_post", ctypes.c_void_p),
        ("model", ctypes.c_void_p),
        ("state_spec", ctypes.c_int32),
        ("nstate", ctypes.c_int32),
        ("nv", ctypes.c_int32),
        ("nu", ctypes.c_int32),
        ("frame_skip", ctypes.c_int32),
        ("m", ctypes.c_int32),
        ("k", ctypes.c_int32),
        ("width", ctypes.c_int32),
        # array addresses (`ndarray.ctypes.data`), set per call
        ("physics_in", ctypes.c_void_p),
        ("warm_in", ctypes.c_void_p),
        ("ctrl", ctypes.c_void_p),
        ("physics_out", ctypes.c_void_p),
        ("warm_out", ctypes.c_void_p),
        ("record", ctypes.c_void_p),
        ("steps", ctypes.c_void_p),
        ("nfields", ctypes.c_int32),
        ("field_len", ctypes.c_void_p),
        ("nranges", ctypes.c_int32),
        ("range_col", ctypes.c_void_p),
        ("range_lo", ctypes.c_void_p),
        ("range_hi", ctypes.c_void_p),
        ("range_closed", ctypes.c_void_p),
        ("nthread", ctypes.c_int32),
        ("datas", ctypes.c_void_p),
        ("ctrl_ptr", ctypes.c_void_p),
        ("warm_ptr", ctypes.c_void_p),
        ("field_ptr", ctypes.c_void_p),
        ("next", ctypes.c_int32),
        ("policy", ctypes.c_void_p),  # a Policy, or None for open-loop sequences
    ]


class Policy(ctypes.Structure):
    """Mirror of `prhea_policy` in `_native.c` (closed-loop rollouts)."""

    _fields_ = [
        ("obs_dim", ctypes.c_int32),
        ("hidden1", ctypes.c_int32),
        ("hidden2", ctypes.c_int32),
        ("action_dim", ctypes.c_int32),
        ("obs_column", ctypes.c_void_p),
        ("obs_op", ctypes.c_void_p),
        ("obs_low", ctypes.c_void_p),
        ("obs_high", ctypes.c_void_p),
        ("w1", ctypes.c_void_p),
        ("b1", ctypes.c_void_p),
        ("w2", ctypes.c_void_p),
        ("b2", ctypes.c_void_p),
        ("w3", ctypes.c_void_p),
        ("b3", ctypes.c_void_p),
        ("std", ctypes.c_void_p),
        ("low", ctypes.c_void_p),
        ("high", ctypes.c_void_p),
        ("leak", ctypes.c_double),
        ("noise", ctypes.c_void_p),
        ("record_in", ctypes.c_void_p),
        ("scratch", ctypes.c_void_p),
    ]


class Kernel:
    """The loaded kernel's rollout functions and the MuJoCo function pointers they need."""

    def __init__(self, library: native_library.Library, libmujoco: ctypes.CDLL) -> None:
        library.check_struct("prhea_job_size", Job)
        library.check_struct("prhea_policy_size", Policy)
        self.library = library
        self.pool_create, self.pool_destroy = library.pool_create, library.pool_destroy
        self.pool_run = library.function(
            "prhea_pool_run", [ctypes.c_void_p, ctypes.POINTER(Job)], ctypes.c_int32
        )

        def address(name: str) -> int:
            return ctypes.cast(getattr(libmujoco, name), ctypes.c_void_p).value

        self.mj_step = address("mj_step")
        self.mj_set_state = address("mj_setState")
        self.mj_get_state = address("mj_getState")
        self.mj_rne_post = address("mj_rnePostConstraint")


def _libmujoco() -> Path | None:
    folder = Path(mujoco.__file__).parent
    candidates = sorted(folder.glob("libmujoco.so*")) + sorted(folder.glob("libmujoco*.dylib"))
    return candidates[0] if candidates else None


def load() -> Kernel | None:
    """The rollout kernel, or None if the library was not built (or `PRHEA_NO_NATIVE` is
    set) or MuJoCo's library is not found. A stale library raises
    `prhea.kernel.StaleKernelError`."""
    library = native_library.load()
    return None if library is None else _bind(library)


@cache
def _bind(library: native_library.Library) -> Kernel | None:
    libmujoco = _libmujoco()
    if libmujoco is None:
        return None
    try:
        mujoco_library = ctypes.CDLL(str(libmujoco))
    except OSError:
        return None
    return Kernel(library, mujoco_library)


def field_address(view: np.ndarray) -> int:
    """Address of an MjData field view; it must be contiguous memory inside the MjData."""
    if view.base is None or not view.flags.c_contiguous or view.dtype != np.float64:
        raise ValueError("a native field must be a contiguous float64 view into MjData")
    return view.ctypes.data


class NativeModel(ForwardModel):
    """The native kernel (`prhea/_native.c`): whole batches in C threads, no Python per step.

    Each thread owns an MjData; the kernel restores state and warm start, steps, runs
    `mj_rnePostConstraint` where the task reads `cfrc_ext`, copies the task's fields, and stops
    a sequence at its first step outside the task's healthy ranges.
    """

    backend = "native"  # what `--backend` calls it

    def __init__(self, env: gym.Env, task: Task, kernel: Kernel, threads: int | None) -> None:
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
        self._field_ptr = _addresses([field_address(v) for row in views for v in row])
        self._data_ptr = _addresses([d._address for d in self._datas])
        self._ctrl_ptr = _addresses([field_address(d.ctrl) for d in self._datas])
        self._warm_ptr = _addresses([field_address(d.qacc_warmstart) for d in self._datas])
        self._ranges = self._range_columns()
        self._obs_program = self._observation_program()
        self._warned_python_policy = False
        self._job_template = self._job()
        pool = kernel.pool_create(self.threads)
        if not pool:
            raise RuntimeError("the native kernel could not allocate its thread pool")
        self._pool = pool
        # The pool's threads end with this model, closed or not.
        self._finalizer = weakref.finalize(self, kernel.pool_destroy, pool)

    @property
    def pool(self) -> int | None:
        """The kernel's thread pool (None once closed), which the native learner may share
        (`prhea.learner.NativeLearner`): training alternates planning and learning, and one
        pool's threads leave the cores to each other where two pools' idle workers would
        spin beside the busy ones."""
        return self._pool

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

    def _observation_program(self) -> ObservationProgram | None:
        """The task's observation as a program the kernel runs (`prhea.sim.obsprogram`)."""
        return compile_observation(
            lambda rows: self.task.observation(self._record_rows(rows)), self._width, self.obs_dim
        )

    def _runs_policy(self, policy: GaussianMLPPolicy) -> bool:
        # the kernel writes the policy's actions as the controls
        fits = self._obs_program is not None and self.model.nu == self.action_dim
        if not fits and not self._warned_python_policy:
            self._warned_python_policy = True
            why = (
                "its observation is not one copy, sin, cos or clip of a recorded quantity "
                "per element"
                if self._obs_program is None
                else "it has other controls than actions"
            )
            warnings.warn(
                f"{type(self.env).__name__}: closed-loop policy rollouts run the policy in "
                f"Python, not in the native kernel ({why}); they are exact, but slower",
                RuntimeWarning,
                stacklevel=3,
            )
        return fits and len(policy.layers) == 3

    def _job(self) -> Job:
        """The kernel's job with everything that does not change between calls."""
        kernel, (col, low, high, closed) = self.kernel, self._ranges  # arrays kept by self
        return Job(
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
        program = self._obs_program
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
        spec = Policy(
            obs_dim=self.obs_dim,
            hidden1=hidden1,
            hidden2=hidden2,
            action_dim=self.action_dim,
            obs_column=program.column.ctypes.data,
            obs_op=program.op.ctypes.data,
            obs_low=program.low.ctypes.data,
            obs_high=program.high.ctypes.data,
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
        self, states: Any, control: np.ndarray, policy: Policy | None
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
        super().close()
        self._finalizer()
        self._pool = None


def _addresses(values: list[int]) -> ctypes.Array:
    return (ctypes.c_void_p * len(values))(*values)
