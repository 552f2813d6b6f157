"""Networks, loss and the jitted update loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from prhea import nets


def small_params():
    return nets.init_params(jax.random.key(0), obs_dim=3, action_dim=2)


def test_shapes_and_initialisation():
    params = small_params()
    assert {k: v.shape for k, v in params.items()} == nets.param_shapes(3, 2)
    w2 = np.asarray(params["policy/w2"])
    np.testing.assert_allclose(w2.T @ w2, 2 * np.eye(128), atol=1e-4)  # orthogonal, gain sqrt 2
    head = np.asarray(params["policy/w3"])
    np.testing.assert_allclose(head.T @ head, 1e-4 * np.eye(2), atol=1e-7)  # gain 0.01
    assert not np.any(np.asarray(params["value/b1"]))
    assert not np.any(np.asarray(params["policy/log_std"]))
    # policy and value share nothing
    assert not np.allclose(params["policy/w1"], params["value/w1"])


def test_loss_matches_a_hand_computed_case():
    # One-unit-wide layers are replaced by explicit weights: leaky ReLU of known inputs.
    params = {k: jnp.zeros(v) for k, v in nets.param_shapes(1, 1).items()}
    params["policy/w1"] = params["policy/w1"].at[0, 0].set(1.0)
    params["policy/w2"] = params["policy/w2"].at[0, 0].set(1.0)
    params["policy/w3"] = params["policy/w3"].at[0, 0].set(2.0)
    params["policy/b3"] = jnp.array([0.5])
    params["policy/log_std"] = jnp.array([math.log(0.5)])
    params["value/w1"] = params["value/w1"].at[0, 0].set(1.0)
    params["value/w2"] = params["value/w2"].at[0, 0].set(1.0)
    params["value/w3"] = params["value/w3"].at[0, 0].set(3.0)
    obs = jnp.array([[1.0], [-1.0]])
    actions = jnp.array([[2.0], [0.0]])
    returns = jnp.array([4.0, 1.0])
    # s = 1: hidden 1 -> 1, mean 2 * 1 + 0.5 = 2.5, V = 3.
    # s = -1: hidden -0.2 -> -0.04, mean 2 * -0.04 + 0.5 = 0.42, V = -0.12.
    means, values, std = np.array([2.5, 0.42]), np.array([3.0, -0.12]), 0.5
    a, r = np.array([2.0, 0.0]), np.array([4.0, 1.0])
    nll = 0.5 * ((a - means) / std) ** 2 + math.log(std) + 0.5 * math.log(2 * math.pi)
    expected = np.mean(nll) + np.mean(0.5 * (r - values) ** 2)
    loss, terms = nets.loss_fn(params, obs, actions, returns)
    assert np.isclose(float(loss), expected, rtol=1e-6)
    assert np.isclose(float(terms["policy_loss"]), np.mean(nll), rtol=1e-6)
    # gradient of the value bias b3: mean(-(r - V)) ; of log_std: mean(1 - z^2)
    grads = jax.grad(lambda p: nets.loss_fn(p, obs, actions, returns)[0])(params)
    assert np.isclose(float(grads["value/b3"][0]), np.mean(-(r - values)), rtol=1e-5)
    z = (a - means) / std
    assert np.isclose(float(grads["policy/log_std"][0]), np.mean(1 - z**2), rtol=1e-5)


def test_jitted_updates_reduce_the_loss():
    params = small_params()
    optimizer = nets.make_optimizer(nets.LearnConfig())
    state = optimizer.init(params)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((50, 32, 3)).astype(np.float32)
    actions = np.tanh(obs[..., :2]).astype(np.float32)
    returns = obs.sum(-1).astype(np.float32)
    first = float(nets.loss_fn(params, obs[0], actions[0], returns[0])[0])
    for _ in range(6):
        params, state, losses = nets.train_steps(optimizer, params, state, obs, actions, returns)
    last = float(nets.loss_fn(params, obs[0], actions[0], returns[0])[0])
    assert last < first - 0.5
    assert set(losses) == {"policy_loss", "value_loss"}


def test_an_update_clips_the_gradient_to_global_norm_then_applies_rmsprop():
    """One update by hand: g scaled to global norm 0.5, nu = decay + (1 - decay) g^2 (the mean
    square starts at 1), p -= lr g / sqrt(nu + eps)."""
    config = nets.LearnConfig()
    params = small_params()
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((1, 32, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, (1, 32, 2)).astype(np.float32)
    returns = np.full((1, 32), 100.0, np.float32)  # far from V(s) = 0: a large gradient
    grads = jax.grad(lambda p: nets.loss_fn(p, obs[0], actions[0], returns[0])[0])(params)
    norm = math.sqrt(sum(float(jnp.sum(g.astype(jnp.float64) ** 2)) for g in grads.values()))
    assert norm > 20 * config.max_grad_norm  # clipping matters here
    optimizer = nets.make_optimizer(config)
    updated, _, _ = nets.train_steps(
        optimizer, params, optimizer.init(params), obs, actions, returns
    )
    for name, grad in grads.items():
        g = np.asarray(grad, np.float64) * config.max_grad_norm / norm
        nu = config.rms_decay + (1 - config.rms_decay) * g**2
        expected = np.asarray(params[name], np.float64) - (
            config.learning_rate * g / np.sqrt(nu + config.rms_eps)
        )
        np.testing.assert_allclose(updated[name], expected, rtol=1e-4, atol=1e-6, err_msg=name)


def test_numpy_inference_equals_jax():
    params = small_params()
    params["policy/b3"] = jnp.array([0.3, -0.1])
    obs = np.random.default_rng(1).standard_normal((7, 3))
    numpy_nets = nets.NumpyNets(params)
    np.testing.assert_allclose(
        numpy_nets.policy_mean(obs), nets.policy_mean(params, obs), atol=1e-5
    )
    np.testing.assert_allclose(numpy_nets.value(obs), nets.value(params, obs), atol=1e-5)
