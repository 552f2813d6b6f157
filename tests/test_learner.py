"""The native learning step computes what `nets.train_steps` (JAX) computes."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from prhea import kernel
from prhea.learner import JaxLearner, NativeLearner, make_learner
from prhea.nets import LearnConfig, init_params
from tests.conftest import needs_kernel

KERNEL = kernel.load()


def problem(obs_dim: int, action_dim: int, batch: int, updates: int = 50, seed: int = 0):
    params = {
        k: np.asarray(v) for k, v in init_params(jax.random.key(seed), obs_dim, action_dim).items()
    }
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((updates, batch, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (updates, batch, action_dim)).astype(np.float32)
    returns = (3 * rng.standard_normal((updates, batch))).astype(np.float32)
    return params, (obs, actions, returns)


@needs_kernel
@pytest.mark.parametrize(
    ("obs_dim", "action_dim", "batch"),
    [(11, 3, 32), (1, 1, 5), (17, 6, 33)],  # Hopper's shapes; sizes off the 2 x 32 tiles
)
def test_native_matches_jax(obs_dim, action_dim, batch):
    params, batches = problem(obs_dim, action_dim, batch)
    reference = JaxLearner(params, LearnConfig())
    learner = NativeLearner(params, LearnConfig(), KERNEL, threads=2)
    for _ in range(4):
        expected, got = reference.update(*batches), learner.update(*batches)
        np.testing.assert_allclose(got, expected, rtol=1e-5)
    for name, value in reference.params.items():
        np.testing.assert_allclose(learner.params[name], value, rtol=1e-4, atol=1e-6, err_msg=name)
    for want, have in zip(reference.mean_squares(), learner.mean_squares(), strict=True):
        np.testing.assert_allclose(have, want, rtol=1e-4, atol=1e-9)
    learner.close()


@needs_kernel
def test_native_result_does_not_depend_on_threads():
    params, batches = problem(11, 3, 32)
    one = NativeLearner(params, LearnConfig(), KERNEL, threads=1)
    two = NativeLearner(params, LearnConfig(), KERNEL, threads=2)
    for _ in range(3):
        assert one.update(*batches) == two.update(*batches)
    for name, value in one.params.items():
        np.testing.assert_array_equal(two.params[name], value)


@needs_kernel
@pytest.mark.parametrize("pool_threads", [1, 2, 4])
def test_native_on_a_borrowed_pool_learns_the_same(pool_threads):
    """Training lends the learner the forward model's pool; the pool stays its owner's."""
    params, batches = problem(11, 3, 32)
    own = NativeLearner(params, LearnConfig(), KERNEL, threads=2)
    pool = KERNEL.pool_create(pool_threads)
    borrowing = NativeLearner(params, LearnConfig(), KERNEL, pool=pool)
    for _ in range(3):
        assert own.update(*batches) == borrowing.update(*batches)
    for name, value in own.params.items():
        np.testing.assert_array_equal(borrowing.params[name], value)
    borrowing.close()
    KERNEL.pool_destroy(pool)  # not destroyed by the learner: this would crash if it were
    own.close()


# Random parameters (the bits compared need no trained or JAX-initialised ones), so the
# two processes skip JAX (its import and its initialisers' compilation)
WIDE_TILES_PROBE = """
import hashlib, numpy as np
from prhea import kernel
from prhea.learner import NativeLearner
from prhea.config import LearnConfig
from prhea.mlp import param_shapes
digest = hashlib.sha256()
rng = np.random.default_rng(0)
for obs_dim, action_dim, batch in [(11, 3, 32), (1, 1, 5), (17, 6, 33), (348, 17, 31)]:
    shapes = param_shapes(obs_dim, action_dim)
    params = {k: (0.3 * rng.standard_normal(s)).astype(np.float32) for k, s in shapes.items()}
    obs = rng.standard_normal((20, batch, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (20, batch, action_dim)).astype(np.float32)
    returns = (3 * rng.standard_normal((20, batch))).astype(np.float32)
    learner = NativeLearner(params, LearnConfig(), kernel.load(), threads=2)
    for _ in range(3):
        digest.update(np.array(learner.update(obs, actions, returns)).tobytes())
    for name in sorted(learner.params):
        digest.update(learner.params[name].tobytes())
    learner.close()
print(digest.hexdigest())
"""


@needs_kernel
def test_avx512_tiles_give_the_same_bits_as_the_avx2_ones():
    """The learner's matrix products take AVX-512 tiles where the CPU has them; each element
    goes through the same operations as in the 8-float tiles (PRHEA_NO_AVX512 keeps those)."""
    digests = []
    for off in ("", "1"):
        env = {**os.environ, "PRHEA_NO_AVX512": off}
        run = subprocess.run(
            [sys.executable, "-c", WIDE_TILES_PROBE], env=env, capture_output=True, text=True
        )
        assert run.returncode == 0, run.stderr
        digests.append(run.stdout.strip())
    assert digests[0] == digests[1]


@pytest.mark.parametrize("backend", ["jax", pytest.param("native", marks=needs_kernel)])
def test_state_round_trip_continues_exactly(backend):
    """What a checkpoint keeps (parameters, mean squares) is the whole learner state."""
    params, batches = problem(4, 1, 32, updates=10)
    first = make_learner(params, LearnConfig(), backend)
    first.update(*batches)
    saved = ({k: v.copy() for k, v in first.params.items()}, first.mean_squares())
    second = make_learner(params, LearnConfig(), backend)
    second.load(*saved)
    assert first.update(*batches) == second.update(*batches)
    for name, value in first.params.items():
        np.testing.assert_array_equal(second.params[name], value)


@needs_kernel
def test_native_learner_continues_a_jax_state():
    """A checkpoint written with one learner resumes with the other."""
    params, batches = problem(11, 3, 32)
    jax_learner = JaxLearner(params, LearnConfig())
    jax_learner.update(*batches)
    native_learner = NativeLearner(params, LearnConfig(), KERNEL)
    native_learner.load(jax_learner.params, jax_learner.mean_squares())
    np.testing.assert_allclose(
        native_learner.update(*batches), jax_learner.update(*batches), rtol=1e-5
    )


def test_unknown_learner_is_rejected():
    params, _ = problem(4, 1, 8)
    with pytest.raises(ValueError, match="unknown learner"):
        make_learner(params, LearnConfig(), "torch")


def test_asking_for_the_native_learner_without_the_kernel_is_a_clear_error(monkeypatch):
    from prhea.config import LearnerUnavailableError

    params, _ = problem(3, 2, 4)
    monkeypatch.delenv(kernel.DISABLE_VARIABLE, raising=False)
    monkeypatch.setattr(kernel, "load", lambda: None)
    with pytest.raises(LearnerUnavailableError, match="not built"):
        make_learner(params, LearnConfig(), "native")
    assert issubclass(LearnerUnavailableError, ValueError)
    assert isinstance(make_learner(params, LearnConfig(), "auto"), JaxLearner)  # the fallback
