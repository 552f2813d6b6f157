"""CMA-ES: the paper's settings, verbatim injection, own generator, and that it optimises."""

import numpy as np
import pytest

from prhea.optim import CMAES, Problem, PyCMA, paper_population_size


class Run:
    """One run of an optimiser through its explicit-state interface."""

    def __init__(self, cls, low, high, rng, population_size=None):
        self.optimizer, self.rng = cls(), rng
        size = population_size or paper_population_size(len(low))
        self.state = self.optimizer.init(Problem(low, high, size), {})
        self.population_size = size

    def ask(self, injected=None):
        x, self.state = self.optimizer.ask(self.state, self.rng, injected)
        return x

    def tell(self, x, f):
        self.state = self.optimizer.tell(self.state, x, f)


def test_paper_population_sizes():
    assert paper_population_size(60) == 16  # Hopper, H = 20
    assert paper_population_size(340) == 21  # Humanoid, H = 20


@pytest.mark.parametrize("cls", [CMAES, PyCMA])
def test_settings_and_bounds(cls):
    low, high = -np.ones(12), 2 * np.ones(12)
    es = Run(cls, low, high, np.random.default_rng(0))
    assert es.population_size == paper_population_size(12)
    x = es.ask()
    assert x.shape == (es.population_size, 12)
    assert np.all(x >= low) and np.all(x <= high)
    # mean at the middle of the box, sigma0 = 0.3 x range: the sample spread says so
    samples = np.concatenate(
        [Run(cls, low, high, np.random.default_rng(s)).ask() for s in range(40)]
    )
    assert abs(samples.mean() - 0.5) < 0.05
    inner = samples[(samples > low[0]) & (samples < high[0])]
    # N(0.5, 0.9^2) truncated to [-1, 2] (+-1.667 sigma) has std 0.717
    assert 0.69 < inner.std() < 0.745


@pytest.mark.parametrize("cls", [CMAES, PyCMA])
def test_injected_solutions_are_verbatim(cls):
    es = Run(cls, -np.ones(6), np.ones(6), np.random.default_rng(0))
    injected = np.array([[0.9, -0.9, 0.5, 0.1, -0.2, 1.0]])
    x = es.ask(injected)
    np.testing.assert_array_equal(x[0], injected[0])


@pytest.mark.parametrize("cls", [CMAES, PyCMA])
def test_randomness_comes_from_the_generator_only(cls):
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = Run(cls, -np.ones(5), np.ones(5), np.random.default_rng(9)).ask()
    b = Run(cls, -np.ones(5), np.ones(5), np.random.default_rng(9)).ask()
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


@pytest.mark.parametrize("cls", [CMAES, PyCMA])
def test_maximises_a_shifted_sphere(cls):
    dim = 20
    target = np.linspace(-0.5, 0.5, dim)
    es = Run(cls, -np.ones(dim), np.ones(dim), np.random.default_rng(0))
    best = -np.inf
    for _ in range(150):
        x = es.ask()
        f = -np.sum((x - target) ** 2, axis=1)
        es.tell(x, f)
        best = max(best, f.max())
    assert best > -1e-3


def test_own_cmaes_keeps_up_with_pycma_in_a_planner_budget():
    # 20 generations, as in a planning cycle, on an ill-conditioned ellipsoid.
    dim = 60
    scales = 10 ** np.linspace(0, 2, dim)

    def run(cls, seed):
        es = Run(cls, -np.ones(dim), np.ones(dim), np.random.default_rng(seed))
        best = -np.inf
        for _ in range(20):
            x = es.ask()
            f = -np.sum(scales * (x - 0.3) ** 2, axis=1)
            es.tell(x, f)
            best = max(best, f.max())
        return best

    ours = np.median([run(CMAES, s) for s in range(8)])
    theirs = np.median([run(PyCMA, s) for s in range(8)])
    assert ours >= 1.1 * theirs  # fitness is negative: ours is at most 10% worse


def test_nan_fitness_counts_as_worst():
    """A NaN ranks below every number: the update is the one where it is -inf, not the one
    where it is the best."""

    def mean_after(first):
        es = Run(CMAES, -np.ones(4), np.ones(4), np.random.default_rng(0))
        x = es.ask()
        f = -np.sum(x**2, axis=1)
        f[0] = first
        es.tell(x, f)
        return es.state.mean

    nan = mean_after(np.nan)
    np.testing.assert_array_equal(nan, mean_after(-np.inf))
    assert not np.array_equal(nan, mean_after(np.inf))


@pytest.mark.parametrize("dim", [6, 60])
def test_pycma_skips_its_repair_only_where_it_would_change_nothing(dim, monkeypatch):
    """PyCMA tells pycma to skip its per-solution repair when it measured that no step is long
    enough to be clipped. The run is the one pycma's default gives, bit for bit, with clipped
    solutions (repaired as a no-op) and with steps far outside the distribution (clipped)."""
    import prhea.optim.cmaes as cmaes

    def run(seed):
        es = Run(PyCMA, -np.ones(dim), np.ones(dim), np.random.default_rng(seed))
        trace = []
        for generation in range(24):
            x = es.ask(np.full((1, dim), 0.9) if generation % 7 == 0 else None)
            if generation % 3 == 1:
                x[1] = -np.sign(es.state.es.mean)  # a corner far from the mean: clipped step
            es.tell(x, -np.sum((x - 0.3) ** 2, axis=1))
            trace.append((np.array(es.state.es.mean), es.state.es.sigma, es.state.es.sm.C.copy()))
        return trace

    checks, real = [], cmaes._check_points

    def check_points(es, unit):
        checks.append(real(es, unit))
        return checks[-1]

    monkeypatch.setattr(cmaes, "_check_points", check_points)
    fast = run(3)
    monkeypatch.setattr(cmaes, "_check_points", lambda es, unit: None)
    default = run(3)
    for (m1, s1, c1), (m2, s2, c2) in zip(fast, default, strict=True):
        np.testing.assert_array_equal(m1, m2)
        assert s1 == s2
        np.testing.assert_array_equal(c1, c2)
    assert [] in checks and None in checks  # both paths ran
