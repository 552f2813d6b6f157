"""Forward models: exact, native copies of Gymnasium MuJoCo envs."""

from prhea.sim.backends import make_forward_model
from prhea.sim.mujoco import ForwardModel, Rollout, SimState, UnsupportedEnvError, make_env
from prhea.sim.tasks import PAPER_TASKS

__all__ = [
    "PAPER_TASKS",
    "ForwardModel",
    "Rollout",
    "SimState",
    "UnsupportedEnvError",
    "make_env",
    "make_forward_model",
]
