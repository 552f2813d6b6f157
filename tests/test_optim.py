"""The optimiser interface, for every optimiser: bounds, injection, the generator, unasked
solutions, carries; iCEM, MPPI and predictive sampling's own rules; control parametrisation."""

import warnings

import numpy as np
import pytest

from prhea.config import PlannerConfig
from prhea.optim import OPTIMIZERS, Problem, make_optimizer, option_fields
from prhea.optim.controls import Controls
from prhea.optim.icem import ICEM, ICEMConfig, colored_noise
from prhea.optim.mppi import MPPIConfig, softmax_weights
from prhea.optim.sampling import PredictiveSampling

NAMES = list(OPTIMIZERS)


def sphere(x, target=0.3):
    return -np.sum((x - target) ** 2, axis=1)


def problem(dim=6, population=10, generations=None):
    return Problem(-np.ones(dim), 2 * np.ones(dim), population, generations=generations)


@pytest.mark.parametrize("name", NAMES)
def test_asks_within_bounds_with_injected_rows_verbatim(name):
    optimizer = make_optimizer(name)
    state = optimizer.init(problem(), {})
    injected = np.array([[1.9, -0.9, 0.5, 0.1, -0.2, 2.0]])
    x, state = optimizer.ask(state, np.random.default_rng(0), injected)
    assert x.shape[1] == 6 and 2 <= len(x) <= 10
    np.testing.assert_array_equal(x[0], injected[0])
    assert np.all(x >= -1) and np.all(x <= 2)


@pytest.mark.parametrize("name", NAMES)
def test_injected_rows_are_told_without_warnings(name):
    # the warm start injected every cycle: pycma warned "orphanated injected solution ...
    # could be a bug" when the injected rows came back to it with the unit map's round-off
    optimizer, rng = make_optimizer(name), np.random.default_rng(0)
    injected = np.random.default_rng(1).uniform(-1, 2, (2, 6))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(3):
            state = optimizer.init(problem(generations=4), {})
            for generation in range(4):
                x, state = optimizer.ask(state, rng, injected if generation == 0 else None)
                state = optimizer.tell(state, x, sphere(x))


@pytest.mark.parametrize("name", NAMES)
def test_randomness_comes_from_the_given_generator_only(name):
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    runs = []
    for _ in range(2):
        optimizer, rng = make_optimizer(name), np.random.default_rng(9)
        state = optimizer.init(problem(), {})
        for _ in range(3):
            x, state = optimizer.ask(state, rng)
            state = optimizer.tell(state, x, sphere(x))
        runs.append(x)
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(np.random.get_state()[1], before)


@pytest.mark.parametrize("name", NAMES)
def test_unasked_first_generation_is_accepted_then_search_goes_on(name):
    """p-RHEA's generation 1 is told, never asked for (pycma used to refuse it), and the
    search then beats uniform sampling of the box at the same number of samples."""
    bests, counts = [], []
    for seed in range(5):
        optimizer, rng = make_optimizer(name, sigma_scale=0.1), np.random.default_rng(seed)
        state = optimizer.init(problem(generations=30), {})
        told = np.random.default_rng(seed + 100).uniform(-1, 2, (10, 6))
        state = optimizer.tell(state, told, sphere(told), asked=False)
        best, count = sphere(told).max(), len(told)
        for _ in range(29):
            x, state = optimizer.ask(state, rng)
            state = optimizer.tell(state, x, sphere(x))
            best, count = max(best, sphere(x).max()), count + len(x)
        bests.append(best)
        counts.append(count)
    uniform = [
        sphere(np.random.default_rng(s).uniform(-1, 2, (max(counts), 6))).max() for s in range(5)
    ]
    assert np.median(bests) > np.median(uniform) / 1.5  # fitness is negative


@pytest.mark.parametrize("name", NAMES)
def test_nan_and_minus_inf_are_never_preferred(name):
    optimizer, rng = make_optimizer(name), np.random.default_rng(0)
    state = optimizer.init(problem(generations=10), {})
    x, state = optimizer.ask(state, rng)
    fitness = sphere(x)
    fitness[:3] = [np.nan, -np.inf, np.nan]
    state = optimizer.tell(state, x, fitness)
    carry = optimizer.carry(state)
    for value in carry.values():
        assert np.all(np.isfinite(value))
        # what is carried is built from the finite-fitness rows only
        assert not any(np.array_equal(row, x[i]) for row in value.reshape(-1, 6) for i in range(3))


def test_cmaes_starts_fresh_and_the_others_carry_their_distribution():
    for name in ("cmaes", "pycma"):
        optimizer = make_optimizer(name)
        state = optimizer.init(problem(), {})
        x, state = optimizer.ask(state, np.random.default_rng(0))
        assert optimizer.carry(optimizer.tell(state, x, sphere(x))) == {}
    expected = {"icem": {"mean", "elites"}, "mppi": {"mean"}, "ps": {"nominal"}}
    for name, keys in expected.items():
        # white noise: this problem's coordinates are not a time series
        settings = {"noise_beta": 0.0} if name == "icem" else {}
        optimizer, rng = make_optimizer(name, **settings), np.random.default_rng(0)
        state = optimizer.init(problem(generations=20), {})
        for _ in range(20):
            x, state = optimizer.ask(state, rng)
            state = optimizer.tell(state, x, sphere(x, target=1.5))
        carry = optimizer.carry(state)
        assert set(carry) == keys
        # the carried distribution moved from the box's middle (0.5) towards the optimum, and
        # a new cycle samples around it
        center = carry["nominal" if name == "ps" else "mean"]
        assert np.mean(np.abs(center - 1.5)) < 0.5, (name, center)
        fresh = optimizer.init(problem(generations=20), carry)
        samples = np.concatenate(
            [optimizer.ask(fresh, np.random.default_rng(s))[0] for s in range(30)]
        )
        # (the median, which clipping to the bounds leaves in place)
        assert np.all(np.abs(np.median(samples, axis=0) - center) < 0.2), name


def test_icem_population_decays_reuses_elites_and_adds_the_mean_last():
    cfg = ICEMConfig(elites=3, elite_keep=0.5, population_decay=1.25)
    optimizer, rng = ICEM(cfg), np.random.default_rng(0)
    state = optimizer.init(problem(population=16, generations=5), {})
    sizes, kept = [], None
    for _ in range(5):
        x, state = optimizer.ask(state, rng)
        sizes.append(len(x))
        if kept is not None:  # ceil(0.5 x 3) = 2 elites of the last generation, verbatim
            np.testing.assert_allclose(x[:2], kept, rtol=0, atol=1e-12)
        state = optimizer.tell(state, x, sphere(x))
        kept = optimizer.carry(state)["elites"]
    assert sizes == [16, 12, 10, 8, 6]  # max(16 x 1.25^-g, 2K)


def test_icem_mean_enters_the_last_generation():
    optimizer, rng = ICEM(ICEMConfig(elites=2, elite_keep=0.0)), np.random.default_rng(0)
    state = optimizer.init(problem(population=8, generations=2), {})
    x, state = optimizer.ask(state, rng)
    state = optimizer.tell(state, x, sphere(x))
    x, _ = optimizer.ask(state, rng)
    np.testing.assert_allclose(x[0], state.box.from_unit(state.mean), rtol=0, atol=1e-12)


@pytest.mark.parametrize("length", [20, 21, 5])
def test_colored_noise_has_unit_variance_and_more_correlation_with_beta(length):
    lag1 = []
    for beta in (0.0, 1.0, 2.0, 3.0):
        x = colored_noise(np.random.default_rng(0), beta, (20000, length))
        assert abs(x.std() - 1) < 0.02
        lag1.append(np.mean(x[:, 1:] * x[:, :-1]))
    assert abs(lag1[0]) < 0.02  # white
    assert lag1 == sorted(lag1) and lag1[2] > 0.3


def test_mppi_weights_follow_the_temperature():
    fitness = np.array([1.0, 0.5, 0.0, -np.inf, np.nan])
    cold = softmax_weights(fitness, 0.01)
    hot = softmax_weights(fitness, 100.0)
    assert cold[0] > 0.999 and np.all(cold[3:] == 0)
    np.testing.assert_allclose(hot[:3], 1 / 3, atol=0.01)
    assert hot[3] == 0 and hot[4] == 0
    assert softmax_weights(np.array([-np.inf, np.nan]), 0.1) is None


def test_predictive_sampling_evaluates_the_nominal_once_and_keeps_the_best():
    optimizer, rng = PredictiveSampling(), np.random.default_rng(0)
    nominal = np.full(6, 0.5)
    state = optimizer.init(problem(), {"nominal": nominal})
    x, state = optimizer.ask(state, rng)
    np.testing.assert_allclose(x[0], nominal, rtol=0, atol=1e-12)
    fitness = np.full(len(x), -10.0)
    fitness[0] = 0.0  # the nominal is best: it stays
    state = optimizer.tell(state, x, fitness)
    np.testing.assert_allclose(optimizer.carry(state)["nominal"], nominal, rtol=0, atol=1e-12)
    x, state = optimizer.ask(state, rng)
    assert not np.any(np.all(np.isclose(x, nominal), axis=1))  # only perturbations now
    fitness = np.full(len(x), -1.0)
    fitness[4] = 1.0
    state = optimizer.tell(state, x, fitness)
    np.testing.assert_allclose(optimizer.carry(state)["nominal"], x[4], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("settings", "needle"),
    [
        ({"optimizer": "cmaes", "temperature": 1.0}, "--temperature is an option of mppi"),
        ({"optimizer": "mppi", "elites": 3}, "--elites is an option of icem"),
        ({"optimizer": "mppi", "temperature": 0.0}, "temperature"),
        ({"optimizer": "icem", "elites": 0}, "elites"),
        ({"optimizer": "icem", "elite_keep": 1.5}, "elite keep"),
        ({"optimizer": "icem", "population_decay": 0.5}, "population decay"),
        ({"optimizer": "icem", "momentum": 1.0}, "momentum"),
        ({"optimizer": "icem", "noise_beta": -1.0}, "noise beta"),
        ({"optimizer": "nope"}, "unknown optimizer"),
        ({"knots": 0}, "knots"),
        ({"knots": 2.5}, "knots must be an integer"),
        ({"optimizer": "icem", "elites": 3.0}, "elites must be an integer"),
        ({"knots": 21}, "knots"),
        ({"interpolation": "cubic"}, "--interpolation needs --knots"),
        ({"knots": 1, "interpolation": "linear"}, "at least 2 knots"),
        ({"knots": 4, "interpolation": "spline"}, "unknown interpolation"),
    ],
)
def test_bad_planner_settings_are_refused(settings, needle):
    with pytest.raises(ValueError, match=needle):
        PlannerConfig(**settings)


def test_planner_config_builds_from_a_flat_dict_and_passes_settings_on():
    config = PlannerConfig(**{"optimizer": "mppi", "temperature": 0.5, "sigma_scale": 0.2})
    assert config.optimizer_settings() == {"temperature": 0.5, "sigma_scale": 0.2}
    assert make_optimizer("mppi", **config.optimizer_settings()).config == MPPIConfig(
        sigma_scale=0.2, temperature=0.5
    )
    assert PlannerConfig().optimizer_settings() == {"sigma_scale": 0.3}
    # every optimiser option is a planner field, with "the optimiser's default" as None
    fields = PlannerConfig.__dataclass_fields__
    assert all(fields[name].default is None for name in option_fields())


# -- control parametrisation -------------------------------------------------------------------
LOW, HIGH = np.array([-1.0, -2.0]), np.array([1.0, 2.0])


def test_per_step_controls_are_the_actions_and_shift_as_the_paper():
    controls = Controls(5, LOW, HIGH)
    params = np.random.default_rng(0).uniform(-1, 1, (3, 10))
    np.testing.assert_array_equal(controls.actions(params), params.reshape(3, 5, 2))
    shifted = controls.shift(params[0], 2)
    np.testing.assert_array_equal(shifted[:6], params[0, 4:])
    np.testing.assert_array_equal(shifted[6:], np.zeros(4))  # the middle of the box
    np.testing.assert_array_equal(controls.fit(params.reshape(3, 5, 2), np.full(3, 5)), params)


@pytest.mark.parametrize("interpolation", ["zero", "linear", "cubic"])
def test_knots_interpolate_through_their_values_and_fit_back(interpolation):
    controls = Controls(10, LOW, HIGH, knots=4, interpolation=interpolation)
    knots = np.random.default_rng(0).uniform(-0.5, 0.5, (3, 4, 2)) * [1, 2]
    actions = controls.actions(knots.reshape(3, -1))
    assert actions.shape == (3, 10, 2)
    times = controls.knot_times.astype(int)
    np.testing.assert_allclose(actions[:, times], knots, atol=1e-12)  # through the knots
    # the least-squares fit of a knot sequence's actions is that sequence
    fitted = controls.fit(actions, np.full(3, 10))
    np.testing.assert_allclose(fitted, knots.reshape(3, -1), atol=1e-9)


def test_zero_order_knots_hold_and_equal_per_step_when_k_is_h():
    controls = Controls(6, LOW, HIGH, knots=3)
    actions = controls.actions(np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]]))
    np.testing.assert_array_equal(actions[0, :, 0], [0.1, 0.1, 0.3, 0.3, 0.5, 0.5])
    full = Controls(6, LOW, HIGH, knots=6)
    params = np.random.default_rng(1).uniform(-1, 1, (2, 12))
    per_step = Controls(6, LOW, HIGH)
    np.testing.assert_array_equal(full.actions(params), per_step.actions(params))
    np.testing.assert_array_equal(full.shift(params, 2), per_step.shift(params, 2))


def test_linear_knots_shift_along_the_sequence_and_fill_the_middle():
    controls = Controls(10, LOW, HIGH, knots=4, interpolation="linear")  # t_k = 0, 3, 6, 9
    ramp = np.stack([np.linspace(-0.9, 0.9, 4), np.zeros(4)], axis=1).reshape(-1)
    shifted = controls.shift(ramp, 3).reshape(4, 2)
    np.testing.assert_allclose(shifted[:3, 0], np.linspace(-0.9, 0.9, 4)[1:])
    np.testing.assert_array_equal(shifted[3], [0.0, 0.0])  # past the horizon
    # a shift between knots takes the interpolated values
    half = controls.shift(ramp, 1).reshape(4, 2)
    np.testing.assert_allclose(half[:3, 0], controls.actions(ramp[None])[0, [1, 4, 7], 0])


def test_cubic_overshoot_is_clipped_and_fit_uses_only_the_simulated_steps():
    controls = Controls(10, LOW, HIGH, knots=4, interpolation="cubic")
    knots = np.array([[-1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]]).reshape(1, -1)
    actions = controls.actions(knots)
    assert actions[..., 0].max() == 1.0 and actions[..., 0].min() == -1.0
    target = np.zeros((1, 10, 2))
    target[0, :4] = 0.5  # steps after a terminal step 4 are zeros that must not count
    fitted = controls.fit(target, np.array([4]))
    np.testing.assert_allclose(controls.actions(fitted)[0, :4], target[0, :4], atol=1e-9)
