"""Settings whose planning cycle would not fit in memory are refused before any work, in
one line with exit status 2; the estimate they are refused by bounds what a cycle takes."""

import json
import os
import subprocess
import sys
import time

import pytest

from prhea.config import MemoryBoundError, PlannerConfig

# The refusals below must not depend on the machine's memory: cap what prhea sees at 16 GiB
LIMIT = {**os.environ, "PRHEA_MEMORY_LIMIT": str(16 * 2**30)}


def run_cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=LIMIT,
    )


@pytest.mark.parametrize(
    "args",
    [
        ["play", "Hopper-v5", "--horizon", "10000"],
        ["play", "Hopper-v5", "--horizon", "10000", "--optimizer", "pycma"],
        ["bench", "Hopper-v5", "--horizon", "10000"],
        ["train", "Hopper-v5", "--horizon", "10000", "--budget", "1000"],
    ],
    ids=["play", "play-pycma", "bench", "train"],
)
def test_a_cycle_that_cannot_fit_is_refused_in_one_line(args, tmp_path):
    if args[0] == "train":
        args = [*args, "--out", str(tmp_path / "run")]
    started = time.perf_counter()
    result = run_cli(*args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "GiB" in lines[0] and "free" in lines[0] and "D=30000" in lines[0]
    assert time.perf_counter() - started < 120
    assert not (tmp_path / "run" / "progress.csv").exists()


def test_knots_make_a_long_horizon_fit():
    # H = 10000, refused above, with 20 knots searches D = 60: CMA-ES's matrices are tiny,
    # and the rollout buffers fit
    result = run_cli(
        "play", "Hopper-v5", "--horizon", "10000", "--knots", "20", "--generations", "1",
        "--max-steps", "1", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["horizon"] == 10000


MEASURE = """
import json, sys, tracemalloc
import numpy as np
from prhea.config import PlannerConfig
from prhea.planner import Planner, memory_needed
from prhea.sim import make_env, make_forward_model

env = make_env("Hopper-v5")
model = make_forward_model(env, 2)
env.reset(seed=0)
state = model.capture(env.unwrapped.data)
name, horizon = sys.argv[1], int(sys.argv[2])
# a short cycle first, so that first-call allocations are not counted
warm = PlannerConfig(horizon=2, generations=2, optimizer=name)
Planner(model, warm, np.random.default_rng(0)).plan(state)
# numpy reports its allocations to tracemalloc: the peak of the cycle's own, whatever the
# process held before (the RSS high-water mark read 0 when the warm-up had reached it)
tracemalloc.start()
config = PlannerConfig(horizon=horizon, generations=2, optimizer=name)
planner = Planner(model, config, np.random.default_rng(0))
planner.plan(state)
measured = tracemalloc.get_traced_memory()[1]
needed = memory_needed(config, model, planner.dim, planner.population_size)
print(json.dumps({"measured": measured, "estimated": sum(needed.values())}))
"""


@pytest.mark.parametrize(("optimizer", "horizon"), [("cmaes", 500), ("mppi", 10000)])
def test_the_estimate_bounds_the_measured_peak(optimizer, horizon):
    result = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", MEASURE, optimizer, str(horizon)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    sizes = json.loads(result.stdout.strip().splitlines()[-1])
    # an upper estimate, within a small factor of what the cycle took
    assert sizes["measured"] <= sizes["estimated"] < 4 * sizes["measured"] + 2**26, sizes


def test_python_api_refuses_too_before_any_simulation(monkeypatch):
    from prhea import planner
    from prhea.planner import Planner
    from prhea.sim import make_env, make_forward_model

    monkeypatch.setattr(planner, "available_memory", lambda: 16 * 2**30)

    env = make_env("Hopper-v5")
    model = make_forward_model(env, 1)
    with pytest.raises(MemoryBoundError, match="D=30000"):
        Planner(model, PlannerConfig(horizon=10000), None)
    model.close()


def test_sizes_read_as_a_person_reads_them():
    # a horizon of 20 digits in a grid once read as a GiB figure of 34 digits
    from prhea.planner import gibibytes

    assert gibibytes(1.5 * 2**30) == "1.5 GiB"
    assert gibibytes(3.2e24 * 2**30) == "3.2e+24 GiB"
