"""ctypes binding of the native kernel (`prhea/_native.c`, `prhea/_learn.c`).

The kernel steps whole batches in POSIX threads with no Python in the loop, stops each
sequence at its first terminal step, and records the MjData fields the task reads; it also
runs p-RHEA's learning step (bound in `prhea.learner`). The
MuJoCo functions it calls are looked up in the libmujoco that the `mujoco` package loaded,
so both share one MuJoCo. `load()` returns None where the kernel was not built.
"""

from __future__ import annotations

import ctypes
import importlib.util
from functools import cache
from pathlib import Path

import mujoco
import numpy as np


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


# The observation program's operations (OBS_* in _native.c).
OBS_COPY, OBS_SIN, OBS_COS, OBS_CLIP = 0, 1, 2, 3


class Kernel:
    """The loaded kernel and the MuJoCo function pointers it needs."""

    def __init__(self, library: ctypes.CDLL, libmujoco: ctypes.CDLL) -> None:
        self.pool_create = library.prhea_pool_create
        self.pool_create.argtypes = [ctypes.c_int32]
        self.pool_create.restype = ctypes.c_void_p
        self.pool_destroy = library.prhea_pool_destroy
        self.pool_destroy.argtypes = [ctypes.c_void_p]
        self.pool_destroy.restype = None
        self.pool_run = library.prhea_pool_run
        self.pool_run.argtypes = [ctypes.c_void_p, ctypes.POINTER(Job)]
        self.pool_run.restype = ctypes.c_int32
        # The learning step (_learn.c); None in a kernel built before it existed.
        self.learn = getattr(library, "prhea_learn", None)
        if self.learn is not None:
            self.learn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            self.learn.restype = ctypes.c_int32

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


@cache
def load() -> Kernel | None:
    """The native kernel, or None if it was not built or MuJoCo's library is not found."""
    spec = importlib.util.find_spec("prhea._native")
    libmujoco = _libmujoco()
    if spec is None or spec.origin is None or libmujoco is None:
        return None
    try:
        return Kernel(ctypes.CDLL(spec.origin), ctypes.CDLL(str(libmujoco)))
    except OSError:
        return None


def field_address(view: np.ndarray) -> int:
    """Address of an MjData field view; it must be contiguous memory inside the MjData."""
    if view.base is None or not view.flags.c_contiguous or view.dtype != np.float64:
        raise ValueError("a native field must be a contiguous float64 view into MjData")
    return view.ctypes.data
