"""RHEA cycles: determinism, warm start, fitness, and that planning beats random actions."""

import numpy as np
import pytest

from prhea.config import PlannerConfig
from prhea.optim import OPTIMIZERS
from prhea.planner import Planner
from prhea.play import play_episode
from prhea.sim import SimState, make_env, make_forward_model

# every optimiser over per-step actions, and some over knots
SETTINGS = [{"optimizer": name} for name in OPTIMIZERS] + [
    {"optimizer": "cmaes", "knots": 3, "interpolation": "linear"},
    {"optimizer": "icem", "knots": 4, "interpolation": "cubic"},
    {"optimizer": "mppi", "knots": 5},
    {"optimizer": "ps", "knots": 2, "interpolation": "linear"},
]
SETTING_IDS = ["-".join(str(v) for v in s.values()) for s in SETTINGS]
every_setting = pytest.mark.parametrize("settings", SETTINGS, ids=SETTING_IDS)
every_optimizer = pytest.mark.parametrize(
    "settings", SETTINGS[: len(OPTIMIZERS)], ids=list(OPTIMIZERS)
)


def hopper(threads=2):
    env = make_env("Hopper-v5")
    return env, make_forward_model(env, threads)


@every_setting
def test_same_seed_same_actions_and_different_seed_different_actions(settings):
    env, model = hopper()
    config = PlannerConfig(horizon=8, generations=3, **settings)
    runs = []
    for seed in (7, 7, 8):
        episode = play_episode(env, Planner(model, config, np.random.default_rng(seed)), 0, 15)
        runs.append(episode.actions)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


@every_setting
def test_thread_count_does_not_change_the_plan(settings):
    plans = []
    config = PlannerConfig(horizon=10, generations=3, **settings)
    for threads in (1, 2):
        env, model = hopper(threads)
        env.reset(seed=0)
        planner = Planner(model, config, np.random.default_rng(1))
        plans.append(planner.plan(model.capture(env.unwrapped.data)).actions)
    np.testing.assert_array_equal(plans[0], plans[1])


@every_setting
def test_planner_beats_random_actions_on_a_short_hopper_episode(settings):
    env, model = hopper()
    steps = 40
    config = PlannerConfig(horizon=10, generations=4, **settings)
    planner = Planner(model, config, np.random.default_rng(0))
    planned = play_episode(env, planner, seed=0, max_steps=steps).score
    rng = np.random.default_rng(0)
    random_scores = []
    for seed in range(5):
        env.reset(seed=seed)
        score = 0.0
        for _ in range(steps):
            _, reward, terminated, _, _ = env.step(rng.uniform(-1, 1, 3))
            score += reward
            if terminated:
                break
        random_scores.append(score)
    assert planned > max(random_scores) + 5


@every_setting
def test_result_is_the_best_of_all_generations_and_reports_its_returns(settings):
    env, model = hopper()
    env.reset(seed=0)
    config = PlannerConfig(horizon=10, generations=4, **settings)
    planner = Planner(model, config, np.random.default_rng(0))
    state = model.capture(env.unwrapped.data)
    result = planner.plan(state)
    # Re-simulating the returned sequence reproduces its rewards and fitness.
    check = model.simulate(state, result.actions[None])
    np.testing.assert_array_equal(check.rewards[0], result.rewards)
    discount = config.gamma ** np.arange(config.horizon)
    assert np.isclose(result.fitness, config.reward_scale * result.rewards @ discount)
    assert result.length == check.lengths[0]
    # R_t = c r_t + gamma R_{t+1}, and R_0 is the fitness (no value term in RHEA).
    assert np.isclose(result.returns[0], result.fitness)
    np.testing.assert_allclose(
        result.returns[:-1],
        config.reward_scale * result.rewards[: result.length - 1]
        + config.gamma * result.returns[1:],
    )
    assert result.sim_steps <= planner.population_size * config.horizon * config.generations
    assert result.sim_steps > 0


@every_optimizer
def test_warm_start_is_the_shifted_best_verbatim(settings):
    env, model = hopper()
    env.reset(seed=0)
    config = PlannerConfig(horizon=6, generations=2, **settings)
    planner = Planner(model, config, np.random.default_rng(0))
    first = planner.plan(model.capture(env.unwrapped.data))
    planner.advance(2)
    seen = []
    original = model.simulate

    def spy(state, actions, record_obs=False):
        seen.append(actions.copy())
        return original(state, actions, record_obs)

    model.simulate = spy
    planner.plan(model.capture(env.unwrapped.data))
    individual0 = seen[0][0]
    np.testing.assert_array_equal(individual0[:4], first.actions[2:])
    np.testing.assert_array_equal(individual0[4:], np.zeros((2, 3)))  # middle of the box


@pytest.mark.parametrize("warm_steps", [0, 7])  # at time 0 and later in an episode
def test_diverged_state_is_terminal_and_never_picked(warm_steps):
    env, model = hopper()
    env.reset(seed=0)
    for _ in range(warm_steps):
        env.step(np.zeros(3))
    good = model.capture(env.unwrapped.data)
    physics = good.physics.copy()
    nq = model.model.nq
    physics[1 + nq : 1 + nq + model.model.nv] = 1e12  # MuJoCo resets such a state
    bad = SimState(physics, good.warmstart, good.record)
    rollout = model.simulate(bad, np.zeros((3, 5, 3)))
    assert rollout.diverged.all() and rollout.terminated.all()
    assert (rollout.lengths == 1).all()
    planner = Planner(model, PlannerConfig(horizon=5, generations=2), np.random.default_rng(0))
    fitness, _ = planner._fitness(rollout)
    assert np.all(fitness == -np.inf)


class ConstantPrior:
    """A stand-in prior: a fixed policy for generation 1 and V(s) = 2 for every state."""

    def __init__(self, action):
        self.action = action

    def first_generation(self, model, state, population, horizon):
        return model.simulate_policy(
            state, lambda obs: np.tile(self.action, (len(obs), 1)), population, horizon
        )

    def value(self, obs):
        return np.full(len(obs), 2.0)


def fallen(model, state):
    """`state` with the Hopper's torso below its healthy height: the first step terminates."""
    physics, record = state.physics.copy(), {k: v.copy() for k, v in state.record.items()}
    physics[1 + 1] = record["qpos"][1] = 0.5  # [time, qpos...]: qpos[1] is the height z
    return SimState(physics, state.warmstart, record)


@pytest.mark.parametrize("weight", [1.0, 0.0, 2.5])
@pytest.mark.parametrize("falls", [False, True])
def test_prior_hook_seeds_generation_one_and_adds_the_value_term(falls, weight):
    # value_weight (not in the paper; 1 is) weighs V(s_L) in the fitness; the value
    # targets (returns) bootstrap from V(s_L) itself whatever the weight
    env, model = hopper()
    env.reset(seed=0)
    config = PlannerConfig(horizon=5, generations=1, value_weight=weight)
    action = np.array([0.1, -0.2, 0.3])
    planner = Planner(model, config, np.random.default_rng(0), prior=ConstantPrior(action))
    state = model.capture(env.unwrapped.data)
    result = planner.plan(fallen(model, state) if falls else state)
    assert result.terminated == falls and result.length == (1 if falls else 5)
    np.testing.assert_array_equal(
        result.actions[: result.length], np.tile(action, (5, 1))[: result.length]
    )
    discount = config.gamma ** np.arange(5)
    rewards = config.reward_scale * result.rewards @ discount
    value = 0.0 if falls else config.gamma**result.length * 2.0  # s_L is not terminal: V = 2
    assert np.isclose(result.fitness, rewards + weight * value, rtol=1e-12)
    assert np.isclose(result.returns[0], rewards + value, rtol=1e-12)


def test_an_episodes_wall_time_leaves_out_its_video_frames():
    # `play --video` renders a frame after every step: timings compared with and without a
    # video must not differ by the rendering
    import time

    env, model = hopper(threads=1)
    config = PlannerConfig(horizon=3, generations=1)
    frames = []
    episode = play_episode(
        env,
        Planner(model, config, np.random.default_rng(0)),
        seed=0,
        max_steps=3,
        on_frame=lambda: frames.append(time.sleep(0.2)),
    )
    assert len(frames) == 4  # after the reset and after each step
    assert episode.wall_s < 0.2, episode.wall_s  # 0.8 s of frames, a few ms of planning
