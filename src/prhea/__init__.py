"""prhea: rolling-horizon evolution with learned priors (p-RHEA) on exact MuJoCo copies."""

from prhea.config import PlannerConfig, default_budget
from prhea.optim import (
    CMAES,
    ICEM,
    MPPI,
    OPTIMIZERS,
    PredictiveSampling,
    PyCMA,
    make_optimizer,
    paper_population_size,
)
from prhea.planner import Planner, PlanResult, Prior
from prhea.play import Episode, play_episode, replay_return, save_trajectory
from prhea.sim import (
    PAPER_TASKS,
    ForwardModel,
    Rollout,
    SimState,
    UnsupportedEnvError,
    make_env,
    make_forward_model,
)

__version__ = "0.1.0"

__all__ = [
    "CMAES",
    "ICEM",
    "MPPI",
    "OPTIMIZERS",
    "PAPER_TASKS",
    "Episode",
    "ForwardModel",
    "PlanResult",
    "Planner",
    "PlannerConfig",
    "PredictiveSampling",
    "Prior",
    "PyCMA",
    "Rollout",
    "SimState",
    "UnsupportedEnvError",
    "default_budget",
    "make_env",
    "make_forward_model",
    "make_optimizer",
    "paper_population_size",
    "play_episode",
    "replay_return",
    "save_trajectory",
]
