"""The observation compiler: a task's observation as a program the native kernel runs.

For closed-loop rollouts in the kernel (p-RHEA's generation 1), each observation element must
be one operation on one column of the kernel's record row: a copy, sin, cos or clip (OBS_* in
`_native.c`). `compile_observation` finds that program by probing the task's observation and
checks it on random rows; where the observation is not of that form, there is no program,
and the rollouts call the policy from Python.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# The program's operations (OBS_* in _native.c).
OBS_COPY, OBS_SIN, OBS_COS, OBS_CLIP = 0, 1, 2, 3


@dataclass(frozen=True)
class ObservationProgram:
    """Element o of the observation is `op[o]` applied to record column `column[o]`, clipped
    to [low[o], high[o]] where the op is OBS_CLIP."""

    column: np.ndarray  # int32 (obs_dim,)
    op: np.ndarray  # int32 (obs_dim,)
    low: np.ndarray  # float64 (obs_dim,)
    high: np.ndarray  # float64 (obs_dim,)


def compile_observation(
    observe: Callable[[np.ndarray], np.ndarray], width: int, obs_dim: int
) -> ObservationProgram | None:
    """The program of `observe` (record rows (n, width) -> observations (n, obs_dim)), or
    None where some element is not one copy, sin, cos or clip of one column."""
    rng = np.random.default_rng(0)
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
    op = np.full(obs_dim, -1, dtype=np.int32)
    low, high = np.full(obs_dim, -np.inf), np.full(obs_dim, np.inf)
    for o in range(obs_dim):
        y = seen[:, o]
        if np.array_equal(y, probes):
            op[o] = OBS_COPY
        elif np.array_equal(y, np.sin(probes)):
            op[o] = OBS_SIN
        elif np.array_equal(y, np.cos(probes)):
            op[o] = OBS_COS
        elif np.array_equal(y, np.clip(probes, y[0], y[-1])):
            op[o], low[o], high[o] = OBS_CLIP, y[0], y[-1]
        else:
            return None
    rows = rng.uniform(-30.0, 30.0, (64, width))
    values = rows[:, column]
    ops = {
        OBS_COPY: values,
        OBS_SIN: np.sin(values),
        OBS_COS: np.cos(values),
        OBS_CLIP: np.clip(values, low, high),
    }
    expected = np.select([op == key for key in ops], list(ops.values()))
    if not np.array_equal(observe(rows), expected):
        return None
    return ObservationProgram(column, op, low, high)
