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
