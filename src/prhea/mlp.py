"""The policy network as plain data, shared by the networks (`prhea.nets`) and the simulator.

`GaussianMLPPolicy` describes one of p-RHEA's closed-loop policies (Section III-B): a
leaky-ReLU MLP mean, a state-independent std and the noise drawn beforehand. A forward model
runs it (`ForwardModel.simulate_policy`; the native kernel evaluates it without leaving C),
and `NumpyNets` builds it from network parameters. It depends on numpy alone, so that
`nets` and `learner` need nothing from `prhea.sim`, and the planner's prior (`prhea.prior`)
nothing from JAX.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Layers = tuple[tuple[np.ndarray, np.ndarray], ...]
# Network parameters by name (`policy/w1`, ...): float32 arrays, NumPy's or JAX's
Params = dict[str, np.ndarray]

HIDDEN = 128  # units in each of the two hidden layers of both networks
LEAK = 0.2  # the leaky ReLU's negative slope


def param_shapes(obs_dim: int, action_dim: int) -> dict[str, tuple[int, ...]]:
    """Every parameter's name and shape: the checkpoint format's `params/...` arrays."""
    shapes: dict[str, tuple[int, ...]] = {}
    for net, out in (("policy", action_dim), ("value", 1)):
        shapes[f"{net}/w1"] = (obs_dim, HIDDEN)
        shapes[f"{net}/b1"] = (HIDDEN,)
        shapes[f"{net}/w2"] = (HIDDEN, HIDDEN)
        shapes[f"{net}/b2"] = (HIDDEN,)
        shapes[f"{net}/w3"] = (HIDDEN, out)
        shapes[f"{net}/b3"] = (out,)
    shapes["policy/log_std"] = (action_dim,)
    return shapes


@dataclass(frozen=True)
class GaussianMLPPolicy:
    """A closed-loop policy that the native kernel evaluates itself (p-RHEA's generation 1).

    Sequence i's action at step t is clip(mu(o_t) + std * noise[i, t], low, high), where o_t
    is the observation of the state before the step and mu a leaky-ReLU MLP given as
    `layers` = ((W1, b1), (W2, b2), (W3, b3)), W row-major (inputs, outputs); `noise` holds
    (N, H, action_dim) standard normal draws.
    """

    layers: Layers
    std: np.ndarray
    noise: np.ndarray
    leak: float

    def mean(self, obs: np.ndarray) -> np.ndarray:
        return mlp_forward(self.layers, obs, self.leak)


def mlp_forward(layers: Layers, x: np.ndarray, leak: float) -> np.ndarray:
    """A leaky-ReLU MLP in numpy: `layers` = ((W1, b1), ...), a leaky ReLU after all but the
    last. `GaussianMLPPolicy`'s Python path and `NumpyNets` both evaluate through it."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.where(x > 0, x, leak * x)
    return x


class NumpyNets:
    """The networks evaluated in numpy float64, for the planner's small batches."""

    def __init__(self, params: Params) -> None:
        self.params = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
        self.std = np.exp(self.params["policy/log_std"])
        self.layers = {
            net: tuple((self.params[f"{net}/w{i}"], self.params[f"{net}/b{i}"]) for i in (1, 2, 3))
            for net in ("policy", "value")
        }
        """Each net's ((W1, b1), (W2, b2), (W3, b3)), as `GaussianMLPPolicy` takes them."""

    def policy_mean(self, obs: np.ndarray) -> np.ndarray:
        return mlp_forward(self.layers["policy"], obs, LEAK)

    def value(self, obs: np.ndarray) -> np.ndarray:
        return mlp_forward(self.layers["value"], obs, LEAK)[..., 0]
