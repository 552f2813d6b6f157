"""The native boundary: the library imports, is checked against its ctypes mirrors, can be
switched off, and says when work falls back to Python; the layers import downwards only."""

import ast
import ctypes
import importlib
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from prhea import cli, kernel
from prhea.learner import JaxLearner, make_learner
from prhea.nets import LearnConfig, init_params
from prhea.sim import make_env, make_forward_model, native
from prhea.sim.envcopy import EnvCopyModel
from prhea.sim.native import NativeModel
from prhea.sim.tasks import Hopper
from prhea.sim.threaded import ThreadedModel
from tests.conftest import needs_kernel

SOURCES = Path(kernel.__file__).parent


@needs_kernel
def test_the_native_module_imports():
    module = importlib.import_module("prhea._native")
    assert Path(module.__file__).resolve() == Path(kernel.load().path).resolve()


@pytest.fixture
def fresh_load():
    """`kernel.load()` without its cache, restored afterwards."""
    kernel._load.cache_clear()
    native._bind.cache_clear()
    yield
    kernel._load.cache_clear()
    native._bind.cache_clear()


@needs_kernel
def test_a_library_of_another_abi_version_is_refused_with_the_rebuild_command(
    monkeypatch, fresh_load
):
    monkeypatch.setattr(kernel, "ABI_VERSION", kernel.ABI_VERSION + 1)
    with pytest.raises(kernel.StaleKernelError, match="ABI version") as error:
        kernel.load()
    assert "pip install --no-deps -e" in str(error.value)
    assert kernel.DISABLE_VARIABLE in str(error.value)


@needs_kernel
def test_a_struct_of_another_size_is_refused():
    class Shorter(ctypes.Structure):
        _fields_ = [(name, kind) for name, kind in native.Job._fields_[:-1]]

    with pytest.raises(kernel.StaleKernelError, match="prhea_job has"):
        kernel.load().check_struct("prhea_job_size", Shorter)
    # and the mirrors that prhea uses match the library
    for function, mirror in [
        ("prhea_job_size", native.Job),
        ("prhea_policy_size", native.Policy),
    ]:
        kernel.load().check_struct(function, mirror)


def test_a_stale_library_is_one_line_and_exit_2(monkeypatch, capsys):
    def stale():
        raise kernel.StaleKernelError(kernel.stale_message(str(SOURCES / "_native.so"), "test"))

    monkeypatch.setattr(kernel, "load", stale)
    assert cli.main(["play", "Hopper-v5", "--max-steps", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install --no-deps -e" in err[0], err


def test_prhea_no_native_runs_on_the_fallbacks(monkeypatch):
    monkeypatch.setenv(kernel.DISABLE_VARIABLE, "1")
    assert kernel.load() is None and native.load() is None
    env = make_env("Hopper-v5")
    assert isinstance(make_forward_model(env, threads=1), ThreadedModel)
    with pytest.raises(ValueError, match=f"disabled by {kernel.DISABLE_VARIABLE}"):
        make_forward_model(env, threads=1, backend="native")
    params = {k: np.asarray(v) for k, v in init_params(jax.random.key(0), 3, 1).items()}
    assert isinstance(make_learner(params, LearnConfig()), JaxLearner)
    monkeypatch.setenv(kernel.DISABLE_VARIABLE, "0")  # "0" and "" leave it on
    assert kernel.disabled() is False


class _ScaledHopper(Hopper):
    """Hopper with an observation the kernel cannot build (twice each element)."""

    def observation(self, rec):
        return 2.0 * super().observation(rec)


@needs_kernel
def test_closed_loop_rollouts_that_fall_back_to_python_say_so():
    from tests.test_exactness import mlp_policy

    env = make_env("Hopper-v5")
    env.reset(seed=0)
    model = NativeModel(env, _ScaledHopper(env.unwrapped), native.load(), threads=1)
    start = model.capture(env.unwrapped.data)
    with pytest.warns(RuntimeWarning, match="run the policy in Python"):
        model.simulate_policy(start, mlp_policy(model, 2, 3), 2, 3)
    compiled = make_forward_model(env, threads=1)  # the real Hopper compiles: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compiled.simulate_policy(start, mlp_policy(compiled, 2, 3), 2, 3)


@pytest.mark.parametrize("backend", [pytest.param("native", marks=needs_kernel), "threads"])
@pytest.mark.parametrize("threads", [1, 2])
def test_a_closed_model_refuses_to_run_on_every_backend(backend, threads):
    env = make_env("InvertedPendulum-v5")
    env.reset(seed=0)
    model = make_forward_model(env, threads=threads, backend=backend)
    start = model.capture(env.unwrapped.data)
    model.close()
    with pytest.raises(RuntimeError, match="closed"):
        model.simulate(start, np.zeros((1, 2, 1)))


def test_a_closed_env_copy_model_refuses_to_run():
    env = make_env("Reacher-v5")
    env.reset(seed=0)
    model = make_forward_model(env, threads=1)
    start = model.capture(env.unwrapped.data)
    model.close()
    with pytest.raises(RuntimeError, match="closed"):
        model.simulate(start, np.zeros((1, 2, 2)))


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("module", ["nets.py", "learner.py", "mlp.py", "kernel.py"])
def test_lower_modules_import_nothing_from_sim(module):
    assert not {n for n in _imports(SOURCES / module) if n.startswith("prhea.sim")}


def test_each_backend_is_its_own_module():
    assert NativeModel.__module__ == "prhea.sim.native"
    assert ThreadedModel.__module__ == "prhea.sim.threaded"
    assert EnvCopyModel.__module__ == "prhea.sim.envcopy"
    assert len((SOURCES / "sim" / "mujoco.py").read_text().splitlines()) < 400
