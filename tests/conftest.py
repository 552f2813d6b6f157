import numpy as np
import pytest

from prhea.sim.mujoco import make_env
from prhea.sim.tasks import PAPER_TASKS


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
