"""The forward model's rewards, terminations and observations equal Gymnasium v5's `step()`."""

import gymnasium as gym
import jax
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prhea.mlp import GaussianMLPPolicy
from prhea.nets import LEAK, NumpyNets, init_params
from prhea.sim import make_env, make_forward_model
from prhea.sim.envcopy import EnvCopyModel
from prhea.sim.native import NativeModel
from tests.conftest import needs_kernel, reachable_env

TOLERANCE = 1e-9


def ground_truth(env, actions):
    """Step a copy of `env` (its whole MjData) through each sequence with the env's own step."""
    ref = gym.make(env.spec).unwrapped  # the same kwargs as `env`
    ref.reset(seed=0)
    out = []
    for sequence in actions:
        mujoco.mj_copyData(ref.data, ref.model, env.unwrapped.data)
        rewards, observations, terminated = [], [], False
        for action in sequence:
            obs, reward, terminated, _, _ = ref.step(action)
            rewards.append(reward)
            observations.append(obs)
            if terminated:
                break
        out.append((np.array(rewards), np.array(observations), terminated))
    return out


def assert_matches(env, model, actions):
    rollout = model.simulate(model.capture(env.unwrapped.data), actions, record_obs=True)
    for i, (rewards, observations, terminated) in enumerate(ground_truth(env, actions)):
        length = len(rewards)
        assert rollout.lengths[i] == length
        assert bool(rollout.terminated[i]) == terminated
        np.testing.assert_allclose(rollout.rewards[i, :length], rewards, rtol=0, atol=TOLERANCE)
        assert np.all(rollout.rewards[i, length:] == 0)
        np.testing.assert_allclose(rollout.obs[i, :length], observations, rtol=0, atol=TOLERANCE)
        np.testing.assert_allclose(rollout.final_obs[i], observations[-1], rtol=0, atol=TOLERANCE)
    return rollout


def test_matches_env_step_from_reachable_states(env_id):
    env = reachable_env(env_id, seed=3, steps=25)
    model = make_forward_model(env, threads=2)
    space = env.unwrapped.action_space
    rng = np.random.default_rng(0)
    # Unclipped actions: the control cost uses the raw action, MuJoCo clamps the control.
    actions = rng.uniform(1.5 * space.low, 1.5 * space.high, size=(6, 30, space.shape[0]))
    rollout = assert_matches(env, model, actions)
    model.close()
    if env_id not in ("HalfCheetah-v5", "Swimmer-v5"):  # these never terminate
        assert rollout.terminated.any(), "no sequence terminated midway: the test lost its teeth"


@needs_kernel
def test_the_native_kernel_serves_the_paper_tasks(env_id):
    env = make_env(env_id)
    assert isinstance(make_forward_model(env, threads=1), NativeModel)


def test_matches_right_after_reset(env_id):
    env = make_env(env_id)
    env.reset(seed=11)
    model = make_forward_model(env, threads=1)
    space = env.unwrapped.action_space
    actions = np.random.default_rng(1).uniform(space.low, space.high, size=(3, 8, space.shape[0]))
    assert_matches(env, model, actions)


@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    steps=st.integers(0, 40),
    scale=st.floats(0.1, 2.0),
    env_id=st.sampled_from(["Hopper-v5", "Ant-v5", "InvertedDoublePendulum-v5"]),
)
def test_matches_on_random_states_and_actions(seed, steps, scale, env_id):
    env = reachable_env(env_id, seed, steps)
    model = make_forward_model(env, threads=2)
    space = env.unwrapped.action_space
    rng = np.random.default_rng(seed)
    actions = rng.uniform(scale * space.low, scale * space.high, size=(4, 12, space.shape[0]))
    assert_matches(env, model, actions)
    model.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Ant-v5", "InvertedDoublePendulum-v5"])
def test_python_threads_fallback_matches(env_id):
    env = reachable_env(env_id, seed=5, steps=10)
    model = make_forward_model(env, threads=2, backend="threads")
    space = env.unwrapped.action_space
    actions = np.random.default_rng(2).uniform(space.low, space.high, (5, 25, space.shape[0]))
    assert_matches(env, model, actions)


def test_generic_mujoco_env_uses_env_copies_and_matches():
    # Reacher-v5 is a MujocoEnv with no native task: the exact generic path serves it.
    env = reachable_env("Reacher-v5", seed=0, steps=5)
    model = make_forward_model(env, threads=2)
    assert isinstance(model, EnvCopyModel)
    space = env.unwrapped.action_space
    actions = np.random.default_rng(3).uniform(space.low, space.high, (3, 6, space.shape[0]))
    assert_matches(env, model, actions)


def test_env_copies_carry_each_sequence_between_steps_and_calls():
    """env-copy keeps sequence i's state in its own env copy: closed-loop rollouts (one call
    per step) match the env's own step, and a later call from another start with more
    sequences starts every copy afresh."""
    env = reachable_env("Reacher-v5", seed=1, steps=5)
    model = make_forward_model(env, threads=2)
    assert isinstance(model, EnvCopyModel)
    start = model.capture(env.unwrapped.data)
    closed = model.simulate_policy(start, mlp_policy(model, 5, 12), 5, 12, record_obs=True)
    for i, (rewards, observations, _) in enumerate(ground_truth(env, closed.actions)):
        np.testing.assert_allclose(closed.rewards[i], rewards, rtol=0, atol=TOLERANCE)
        np.testing.assert_allclose(closed.obs[i], observations, rtol=0, atol=TOLERANCE)
    space = env.unwrapped.action_space
    for action in np.random.default_rng(5).uniform(space.low, space.high, (7, 2)):
        env.step(action)  # another start
    actions = np.random.default_rng(6).uniform(space.low, space.high, (8, 10, 2))
    assert_matches(env, model, actions)
    assert_matches(env, model, actions[:3])
    model.close()


def test_custom_reward_weights_are_read_from_the_env():
    env = make_env("Hopper-v5", ctrl_cost_weight=0.5, healthy_reward=3.0)
    env.reset(seed=0)
    model = make_forward_model(env, threads=1)
    actions = np.random.default_rng(4).uniform(-1, 1, (3, 10, 3))
    assert_matches(env, model, actions)


def test_closed_loop_policy_rollouts_match_open_loop_replay():
    env = reachable_env("Hopper-v5", seed=2, steps=5)
    model = make_forward_model(env, threads=2)
    start = model.capture(env.unwrapped.data)
    rng = np.random.default_rng(0)

    def policy(obs):
        return np.clip(0.1 * obs[:, :3] + 0.2 * rng.standard_normal((len(obs), 3)), -1, 1)

    closed = model.simulate_policy(start, policy, population=4, horizon=15, record_obs=True)
    opened = model.simulate(start, closed.actions, record_obs=True)
    np.testing.assert_array_equal(closed.lengths, opened.lengths)
    for i, length in enumerate(closed.lengths):
        np.testing.assert_allclose(closed.rewards[i], opened.rewards[i], atol=TOLERANCE, rtol=0)
        np.testing.assert_allclose(
            closed.obs[i, :length], opened.obs[i, :length], atol=TOLERANCE, rtol=0
        )


def mlp_policy(model, population, horizon, seed=0, scale=30.0):
    """A leaky-ReLU MLP policy with p-RHEA's shapes, its head scaled up so actions vary."""
    params = NumpyNets(init_params(jax.random.key(seed), model.obs_dim, model.action_dim)).params
    layers = tuple(
        (params[f"policy/w{i}"] * (scale if i == 3 else 1.0), params[f"policy/b{i}"])
        for i in (1, 2, 3)
    )
    noise = np.random.default_rng(seed).standard_normal((population, horizon, model.action_dim))
    return GaussianMLPPolicy(layers, np.full(model.action_dim, 0.3), noise, LEAK)


@needs_kernel
def test_native_closed_loop_rollouts_are_exact_and_follow_the_policy(env_id):
    """Generation 1 inside the kernel: its actions replay open loop to the same rewards, and
    each is the policy's action for the observation the env would give at that step."""
    env = reachable_env(env_id, seed=3, steps=4)
    model = make_forward_model(env, threads=2)
    assert isinstance(model, NativeModel)
    assert model._runs_policy(mlp_policy(model, 1, 1))  # the task's observation was compiled
    start = model.capture(env.unwrapped.data)
    policy = mlp_policy(model, population=6, horizon=15)
    closed = model.simulate_policy(start, policy, 6, 15, record_obs=True)
    opened = model.simulate(start, closed.actions)
    np.testing.assert_array_equal(closed.rewards, opened.rewards)
    np.testing.assert_array_equal(closed.lengths, opened.lengths)
    before = np.concatenate(
        (np.repeat(model.observation(start)[None, None], 6, axis=0), closed.obs[:, :-1]), axis=1
    )
    expected = np.clip(
        policy.mean(before) + policy.std * policy.noise, model.action_low, model.action_high
    )
    for i, length in enumerate(closed.lengths):
        np.testing.assert_allclose(closed.actions[i, :length], expected[i, :length], atol=1e-12)
    # the Python path (other backends) draws the same actions from the same noise
    threaded = make_forward_model(env, threads=2, backend="threads")
    python_path = threaded.simulate_policy(start, policy, 6, 15)
    np.testing.assert_array_equal(python_path.lengths, closed.lengths)
    np.testing.assert_allclose(python_path.actions, closed.actions, atol=1e-8)


def test_policy_noise_of_the_wrong_shape_and_nan_actions_are_rejected():
    env = reachable_env("Hopper-v5", seed=0, steps=2)
    model = make_forward_model(env, threads=1)
    start = model.capture(env.unwrapped.data)
    with pytest.raises(ValueError, match="noise must have shape"):
        model.simulate_policy(start, mlp_policy(model, 3, 5), population=4, horizon=5)
    broken = mlp_policy(model, 4, 5)
    broken.layers[2][1][:] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite actions"):
        model.simulate_policy(start, broken, population=4, horizon=5)
