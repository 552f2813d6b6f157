"""Policy and value networks, their loss and optimiser (Section IV-A, Table III), in JAX.

Policy: obs -> 128 -> 128 (leaky ReLU, alpha 0.2) -> action mean, plus a state-independent
log-std vector. Value: obs -> 128 -> 128 -> 1. They share no parameters. Weights start
orthogonal (gain sqrt 2; heads 0.01 for the policy mean, 1.0 for the value), biases 0,
log-std 0, as in the authors' implementation (docs/implementation-notes.md).

Loss (equation 5): -log p(a* | s) + 0.5 (R* - V(s))^2, averaged over a minibatch. RMSProp
(lr 3e-3, decay 0.99, eps 1e-5 inside the square root, mean square starting at 1 as in
TensorFlow 1, which the original used) after clipping the gradient to global norm 0.5. The NT
updates of a cycle run as one jitted `lax.scan` (`train_steps`); `prhea.learner` runs the same
step in C by default, tested against this one.

Parameters are a flat dict of float32 arrays named like `policy/w1`, so that a checkpoint
(`prhea.checkpoint`) stores them as named arrays. The planner evaluates the networks in numpy
(`prhea.mlp.NumpyNets`), which is faster than a jitted call for its batches of about 20
states. This is the only module of prhea that imports JAX at its top (`LearnConfig` lives in
`prhea.config`, re-exported here): a command that never learns starts without JAX, whose
import costs about 2 s of CPU.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import optax

from prhea.config import LearnConfig
from prhea.mlp import HIDDEN, LEAK, NumpyNets, param_shapes  # noqa: F401 (re-exported)

Params = dict[str, jax.Array]  # `prhea.mlp.Params`, as JAX holds them

LOG_2PI = math.log(2 * math.pi)


def init_params(key: jax.Array, obs_dim: int, action_dim: int) -> Params:
    """Orthogonal weights (gain sqrt 2, policy head 0.01, value head 1), zero biases."""
    gains = {"w1": math.sqrt(2), "w2": math.sqrt(2)}
    head_gain = {"policy": 0.01, "value": 1.0}
    params: Params = {}
    for name, shape in param_shapes(obs_dim, action_dim).items():
        net, leaf = name.split("/")
        if leaf.startswith("w"):
            key, sub = jax.random.split(key)
            gain = gains.get(leaf, head_gain[net])
            params[name] = jax.nn.initializers.orthogonal(gain)(sub, shape, jnp.float32)
        else:
            params[name] = jnp.zeros(shape, jnp.float32)
    return params


def _mlp(params: Params, net: str, x: jax.Array) -> jax.Array:
    h = x @ params[f"{net}/w1"] + params[f"{net}/b1"]
    h = jnp.where(h > 0, h, LEAK * h)
    h = h @ params[f"{net}/w2"] + params[f"{net}/b2"]
    h = jnp.where(h > 0, h, LEAK * h)
    return h @ params[f"{net}/w3"] + params[f"{net}/b3"]


def policy_mean(params: Params, obs: jax.Array) -> jax.Array:
    return _mlp(params, "policy", obs)


def value(params: Params, obs: jax.Array) -> jax.Array:
    return _mlp(params, "value", obs)[..., 0]


def loss_fn(
    params: Params, obs: jax.Array, actions: jax.Array, returns: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Equation (5) averaged over a minibatch, and its two terms."""
    mean = policy_mean(params, obs)
    log_std = params["policy/log_std"]
    z = (actions - mean) / jnp.exp(log_std)
    neg_log_prob = jnp.sum(0.5 * z**2 + log_std + 0.5 * LOG_2PI, axis=-1)
    value_error = 0.5 * (returns - value(params, obs)) ** 2
    policy_loss, value_loss = jnp.mean(neg_log_prob), jnp.mean(value_error)
    return policy_loss + value_loss, {"policy_loss": policy_loss, "value_loss": value_loss}


def make_optimizer(config: LearnConfig) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.rmsprop(
            config.learning_rate,
            decay=config.rms_decay,
            eps=config.rms_eps,
            initial_scale=1.0,
            eps_in_sqrt=True,
        ),
    )


@partial(jax.jit, static_argnums=0)
def train_steps(
    optimizer: optax.GradientTransformation,
    params: Params,
    opt_state: optax.OptState,
    obs: jax.Array,
    actions: jax.Array,
    returns: jax.Array,
) -> tuple[Params, optax.OptState, dict[str, jax.Array]]:
    """NT minibatch updates in one call: `obs` (NT, B, obs_dim), `actions` (NT, B, A),
    `returns` (NT, B). Returns new params, optimiser state and the mean losses."""

    def update(carry, batch):
        params, opt_state = carry
        (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), terms

    (params, opt_state), terms = jax.lax.scan(update, (params, opt_state), (obs, actions, returns))
    return params, opt_state, jax.tree.map(jnp.mean, terms)
