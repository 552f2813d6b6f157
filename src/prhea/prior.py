"""The learned prior of p-RHEA (Section III-B): a policy for generation 1, a value for s_L."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from prhea.mlp import LEAK, GaussianMLPPolicy, NumpyNets, Params
from prhea.sim import ForwardModel, Rollout, SimState


class LearnedPrior:
    """`planner.Prior` from network parameters.

    Generation 1 is NP closed-loop rollouts: at each step the simulated state goes through the
    policy, an action is drawn from N(mean, exp(log_std)^2), clipped to the bounds, and
    simulated (Algorithm 1, line 4). The standard normal draws of all NP x H steps are taken
    from `rng` up front, so that the native kernel can run the rollouts without Python.
    `value_active()` says whether V(s_L) enters the fitness yet (the buffer holds V_start
    samples; always in real play).
    """

    def __init__(
        self,
        params: Params,
        rng: np.random.Generator,
        value_active: Callable[[], bool] = lambda: True,
    ) -> None:
        self.nets = NumpyNets(params)
        self.rng = rng
        self.value_active = value_active

    def update(self, params: Params) -> None:
        """Use new network parameters (after a learning step)."""
        self.nets = NumpyNets(params)

    def first_generation(
        self, model: ForwardModel, state: SimState, population: int, horizon: int
    ) -> Rollout:
        policy = GaussianMLPPolicy(
            layers=self.nets.layers["policy"],
            std=self.nets.std,
            noise=self.rng.standard_normal((population, horizon, model.action_dim)),
            leak=LEAK,
        )
        return model.simulate_policy(state, policy, population, horizon)

    def value(self, obs: np.ndarray) -> np.ndarray | None:
        return self.nets.value(obs) if self.value_active() else None
