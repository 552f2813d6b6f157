"""prhea: rolling-horizon evolution with learned priors (p-RHEA) on exact MuJoCo copies.

The names below load on first use (PEP 562), so that `import prhea` is cheap: the command
line's entry (`prhea.__main__`) starts without MuJoCo, SciPy or JAX, and a Ctrl-C while
they load is one line, not a traceback.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_HOMES = {
    "prhea.config": ("PlannerConfig", "default_budget"),
    "prhea.optim": (
        "CMAES",
        "ICEM",
        "MPPI",
        "OPTIMIZERS",
        "PredictiveSampling",
        "PyCMA",
        "make_optimizer",
        "paper_population_size",
    ),
    "prhea.planner": ("Planner", "PlanResult", "Prior"),
    "prhea.play": ("Episode", "play_episode", "replay_return", "save_trajectory"),
    "prhea.sim": (
        "PAPER_TASKS",
        "ForwardModel",
        "Rollout",
        "SimState",
        "UnsupportedEnvError",
        "make_env",
        "make_forward_model",
    ),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}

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
assert sorted(__all__) == sorted(_HOME_OF)


def __getattr__(name: str) -> Any:
    if name not in _HOME_OF:
        raise AttributeError(f"module 'prhea' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME_OF[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


if TYPE_CHECKING:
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
