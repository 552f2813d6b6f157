"""The forward model's rewards, terminations and observations equal Gymnasium v5's `step()`."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prhea.sim.mujoco import EnvCopyModel, NativeModel, make_env, make_forward_model
from tests.conftest import reachable_env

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
    assert isinstance(model, NativeModel), "the native kernel was not built"
    space = env.unwrapped.action_space
    rng = np.random.default_rng(0)
    # Unclipped actions: the control cost uses the raw action, MuJoCo clamps the control.
    actions = rng.uniform(1.5 * space.low, 1.5 * space.high, size=(6, 30, space.shape[0]))
    rollout = assert_matches(env, model, actions)
    model.close()
    if env_id not in ("HalfCheetah-v5", "Swimmer-v5"):  # these never terminate
        assert rollout.terminated.any(), "no sequence terminated midway: the test lost its teeth"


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
