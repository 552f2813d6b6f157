"""Action-sequence optimisers behind one interface (`prhea.optim.base.Optimizer`), and
their registry: `OPTIMIZERS[name](Config(...))`, each with a frozen, typed `Config`.

- `cmaes`: prhea's own CMA-ES, fresh every cycle (the paper's);
- `pycma`: pycma's CMA-ES, the reference;
- `icem`: the cross-entropy method with iCEM's improvements (Pinneri et al. 2020);
- `mppi`: model-predictive path integral control (Williams et al.);
- `ps`: predictive sampling (MuJoCo MPC's).
"""

from __future__ import annotations

import dataclasses

from prhea.optim.base import Carry, Optimizer, Problem, paper_population_size
from prhea.optim.cmaes import CMAES, CMAESConfig, PyCMA
from prhea.optim.icem import ICEM, ICEMConfig
from prhea.optim.mppi import MPPI, MPPIConfig
from prhea.optim.sampling import PredictiveSampling, PredictiveSamplingConfig

OPTIMIZERS: dict[str, type] = {
    "cmaes": CMAES,
    "pycma": PyCMA,
    "icem": ICEM,
    "mppi": MPPI,
    "ps": PredictiveSampling,
}

SHARED_OPTIONS = ("sigma_scale",)
"""Settings every optimiser has (the planner's `sigma_scale`)."""


def option_fields() -> dict[str, tuple[dataclasses.Field, tuple[str, ...]]]:
    """Every optimiser-specific setting: its field and the optimisers that have it."""
    options: dict[str, tuple[dataclasses.Field, tuple[str, ...]]] = {}
    for name, cls in OPTIMIZERS.items():
        for f in dataclasses.fields(cls.Config):
            if f.name in SHARED_OPTIONS:
                continue
            owners = options.get(f.name, (f, ()))[1]
            options[f.name] = (f, (*owners, name))
    return options


def make_optimizer(name: str, **settings) -> Optimizer:
    """The optimiser `name` with its config built from `settings` (its fields only)."""
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; choose from {', '.join(OPTIMIZERS)}")
    cls = OPTIMIZERS[name]
    return cls(cls.Config(**settings))


__all__ = [
    "CMAES",
    "ICEM",
    "MPPI",
    "OPTIMIZERS",
    "CMAESConfig",
    "Carry",
    "ICEMConfig",
    "MPPIConfig",
    "Optimizer",
    "PredictiveSampling",
    "PredictiveSamplingConfig",
    "Problem",
    "PyCMA",
    "make_optimizer",
    "option_fields",
    "paper_population_size",
]
