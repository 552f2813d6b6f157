"""The planner with every optimiser: the default one pinned bit for bit to the paper's loop
written out here, p-RHEA's generation 1 told to every optimiser, knots fitted to the policy,
carries shifted between cycles and kept in checkpoints."""

import numpy as np
import pytest

from prhea.checkpoint import load_params
from prhea.config import PlannerConfig
from prhea.optim import CMAES, OPTIMIZERS, Problem, paper_population_size
from prhea.planner import Planner
from prhea.play import play_episode
from prhea.prior import LearnedPrior
from prhea.sim import make_env, make_forward_model


def hopper(threads=2):
    env = make_env("Hopper-v5")
    return env, make_forward_model(env, threads)


def pretrained_prior(model, rng):
    return LearnedPrior(
        load_params("pretrained", "Hopper-v5", model.obs_dim, model.action_dim), rng
    )


def reference_episode(env, model, config, rng, steps, prior=None):
    """The paper's RHEA / p-RHEA, written out: every cycle a fresh CMA-ES over the H x A
    sequence; generation 1 is individual 0 = the shifted previous best (the middle of the box
    in the freed tail) and either CMA-ES samples or, with a prior, the policy's rollouts;
    fitness c sum gamma^t r_t (+ gamma^L V(s_L) where s_L is not terminal), -inf where
    diverged; the best of all generations; its first action is executed."""
    horizon, action_dim = config.horizon, model.action_dim
    population = paper_population_size(horizon * action_dim)
    low, high = np.tile(model.action_low, horizon), np.tile(model.action_high, horizon)
    center = (model.action_low + model.action_high) / 2
    discount = config.gamma ** np.arange(horizon + 1)
    env.reset(seed=0)
    warm, actions = None, []
    for _ in range(steps):
        state = model.capture(env.unwrapped.data)
        cmaes = CMAES()
        es = cmaes.init(Problem(low, high, population), {})
        best_fitness, best = -np.inf, None
        for generation in range(config.generations):
            if generation == 0 and prior is not None:
                rollout = prior.first_generation(
                    model, state, population - (warm is not None), horizon
                )
                if warm is not None:
                    first = model.simulate(state, warm.reshape(1, horizon, action_dim))
                    rollout = type(rollout)(
                        **{
                            k: np.concatenate((getattr(first, k), getattr(rollout, k)))
                            for k in ("actions", "rewards", "lengths", "terminated", "diverged")
                            + ("final_obs",)
                        }
                    )
                x = rollout.actions.reshape(population, -1)
            else:
                x, es = cmaes.ask(es, rng, warm if generation == 0 else None)
                rollout = model.simulate(state, x.reshape(population, horizon, action_dim))
            fitness = config.reward_scale * rollout.rewards @ discount[:horizon]
            if prior is not None:
                value = np.where(rollout.terminated, 0.0, prior.value(rollout.final_obs))
                fitness = fitness + discount[rollout.lengths] * value
            fitness = np.where(rollout.diverged, -np.inf, fitness)
            es = cmaes.tell(es, x, fitness)
            i = int(np.argmax(fitness))
            if fitness[i] > best_fitness:
                best_fitness, best = fitness[i], rollout.actions[i]
        actions.append(best[0])
        _, _, terminated, _, _ = env.step(best[0])
        warm = np.concatenate((best[1:], center[None])).reshape(-1)
        if terminated:
            break
    return np.array(actions)


@pytest.mark.parametrize("with_prior", [False, True], ids=["rhea", "prhea"])
def test_default_planner_is_the_papers_loop_bit_for_bit(with_prior):
    env, model = hopper()
    config = PlannerConfig(horizon=8, generations=3)
    rng = np.random.default_rng(5)
    prior = pretrained_prior(model, rng) if with_prior else None
    episode = play_episode(env, Planner(model, config, rng, prior), seed=0, max_steps=12)
    rng = np.random.default_rng(5)
    prior = pretrained_prior(model, rng) if with_prior else None
    expected = reference_episode(env, model, config, rng, 12, prior)
    np.testing.assert_array_equal(episode.actions, expected)


def test_default_planner_repeats_the_return_recorded_before_the_optimiser_interface():
    # Recorded with the planner of commit b6dc3f8 (CMA-ES built into the cycle).
    env, model = hopper()
    planner = Planner(model, PlannerConfig(horizon=10, generations=4), np.random.default_rng(0))
    episode = play_episode(env, planner, 0, 15)
    assert episode.score == 22.734085396481724
    assert episode.sim_steps == 8390


SETTINGS = [{"optimizer": name} for name in OPTIMIZERS] + [
    {"optimizer": name, "knots": 4, "interpolation": "cubic"} for name in OPTIMIZERS
]


@pytest.mark.parametrize(
    "settings", SETTINGS, ids=["-".join(map(str, s.values())) for s in SETTINGS]
)
def test_every_optimizer_plans_with_the_learned_prior(settings):
    """Generation 1 (policy rollouts) is told to every optimiser, pycma included."""
    env, model = hopper()
    config = PlannerConfig(horizon=8, generations=3, **settings)
    rng = np.random.default_rng(0)
    planner = Planner(model, config, rng, pretrained_prior(model, rng))
    episode = play_episode(env, planner, seed=0, max_steps=4)
    assert episode.length == 4 and np.all(np.abs(episode.actions) <= 1)


def spy(obj, name, calls):
    original = getattr(obj, name)

    def wrapper(*args, **kwargs):
        result = original(*args, **kwargs)
        calls.append((args, kwargs, result))
        return result

    setattr(obj, name, wrapper)


@pytest.mark.parametrize("interpolation", ["zero", "linear", "cubic"])
def test_knot_generation_one_is_the_least_squares_fit_of_the_policy_and_is_simulated(
    interpolation,
):
    env, model = hopper()
    env.reset(seed=0)
    config = PlannerConfig(horizon=10, generations=1, knots=4, interpolation=interpolation)
    rng = np.random.default_rng(0)
    prior = pretrained_prior(model, rng)
    planner = Planner(model, config, rng, prior)
    policy_calls, simulated, told = [], [], []
    spy(prior, "first_generation", policy_calls)
    spy(model, "simulate", simulated)
    spy(planner.optimizer, "tell", told)
    result = planner.plan(model.capture(env.unwrapped.data))
    policy = policy_calls[0][2]
    (state, solutions, fitness), kwargs, _ = told[0]
    assert kwargs == {"asked": False}
    # the told knots are the least-squares fit of the policy's actions over each rollout
    controls = planner.controls
    for i in range(len(solutions)):
        steps = int(policy.lengths[i])
        lstsq, *_ = np.linalg.lstsq(
            controls.basis[:steps], policy.actions[i, :steps] - controls.center, rcond=None
        )
        expected = np.clip((lstsq + controls.center).reshape(-1), controls.low, controls.high)
        np.testing.assert_allclose(solutions[i], expected, rtol=0, atol=1e-12)
    # what was simulated is the fitted sequence, and its steps and the policy's are counted
    fitted_rollout = simulated[0][2]
    np.testing.assert_array_equal(simulated[0][0][1], controls.actions(solutions))
    assert result.sim_steps == policy.sim_steps + fitted_rollout.sim_steps
    i = int(np.argmax(fitness))
    np.testing.assert_array_equal(result.actions, fitted_rollout.actions[i])


@pytest.mark.parametrize("settings", [{"optimizer": "mppi"}, {"optimizer": "icem", "knots": 5}])
def test_carry_is_shifted_into_the_next_cycle_and_survives_a_checkpoint(settings):
    env, model = hopper()
    env.reset(seed=0)
    config = PlannerConfig(horizon=8, generations=3, **settings)
    planner = Planner(model, config, np.random.default_rng(0))
    planner.plan(model.capture(env.unwrapped.data))
    carry = planner.optimizer.carry(planner._final)
    planner.advance(2)
    arrays = planner.state_arrays()
    for name, value in carry.items():
        np.testing.assert_array_equal(arrays[f"carry/{name}"], planner.controls.shift(value, 2))
    for _ in range(2):
        env.step(np.zeros(3))
    state = model.capture(env.unwrapped.data)
    generator = planner.rng.bit_generator.state
    inits = []
    spy(planner.optimizer, "init", inits)
    expected = planner.plan(state).actions
    assert set(inits[0][0][1]) == set(carry)

    def restored(arrays):
        other = Planner(model, config, np.random.default_rng())
        other.rng.bit_generator.state = generator
        other.load_state_arrays(arrays)
        return other

    # a checkpoint's arrays restore the next cycle exactly; without the carry it differs
    np.testing.assert_array_equal(restored(arrays).plan(state).actions, expected)
    old_format = {"warm_start": arrays["warm_start"], "best": arrays["best"]}
    assert not np.array_equal(restored(old_format).plan(state).actions, expected)
    planner.reset()
    assert not any(k.startswith("carry/") for k in planner.state_arrays())


@pytest.mark.parametrize(
    "settings",
    [{"optimizer": name} for name in OPTIMIZERS]
    + [{"optimizer": "icem", "population_size": 30, "knots": 4, "interpolation": "linear"}],
    ids=[*OPTIMIZERS, "icem-np30-knots"],
)
def test_the_candidates_counted_for_the_time_left_are_those_a_cycle_simulates(settings):
    # `prhea experiment` bounds an episode's work by H x `candidates_per_cycle`; on Swimmer,
    # whose sequences never stop early, a cycle simulates exactly that
    from prhea.planner import candidates_per_cycle

    env = make_env("Swimmer-v5")
    model = make_forward_model(env, 1)
    config = PlannerConfig(horizon=4, generations=6, **settings)
    planner = Planner(model, config, np.random.default_rng(0))
    env.reset(seed=0)
    for _ in range(2):  # the second cycle starts from the first one's carry
        plan = planner.plan(model.capture(env.unwrapped.data))
        assert plan.sim_steps == 4 * candidates_per_cycle(config, model.action_dim)
        env.step(plan.actions[0])
        planner.advance(1)
