import os
import shutil
import tempfile

import numpy as np
import pytest

from prhea import kernel
from prhea.sim import PAPER_TASKS, make_env, native

needs_kernel = pytest.mark.skipif(
    native.load() is None,
    reason="prhea's native kernel is not built"
    + (f" ({kernel.DISABLE_VARIABLE} is set)" if kernel.disabled() else ""),
)
"""For tests of the native kernel itself; the rest of the suite runs on the fallbacks too."""


def reachable_env(env_id: str, seed: int, steps: int):
    """An env after `steps` random actions from reset(seed): a reachable, non-reset state."""
    env = make_env(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    space = env.unwrapped.action_space
    for _ in range(steps):
        _, _, terminated, _, _ = env.step(rng.uniform(space.low, space.high))
        if terminated:
            env.reset(seed=seed + 1)
    return env


@pytest.fixture(params=PAPER_TASKS)
def env_id(request):
    return request.param


# JAX compiles its network initialisers (orthogonal weights: QR, sampling) afresh in every
# process, a few seconds of CPU per new training here, and the suite starts dozens of them.
# One persistent compilation cache for the run (in-process tests and the subprocesses they
# start, on every xdist worker) compiles each program once. The cache holds the same
# executables, so nothing computed changes. Its size limit turns on JAX's file lock, which
# the workers' concurrent writes need.
JAX_CACHE = {
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    "JAX_COMPILATION_CACHE_MAX_SIZE": str(2**30),
}


def pytest_configure(config):
    if hasattr(config, "workerinput") or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return  # an xdist worker (its controller made the cache), or the user's own cache
    config.jax_cache = tempfile.mkdtemp(prefix="prhea-tests-jax-")
    os.environ.update(JAX_CACHE, JAX_COMPILATION_CACHE_DIR=config.jax_cache)


def pytest_unconfigure(config):
    if getattr(config, "jax_cache", None):
        shutil.rmtree(config.jax_cache, ignore_errors=True)
