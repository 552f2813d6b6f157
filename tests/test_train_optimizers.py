"""Training with every optimiser from the command line, and runs saved before the optimiser
settings existed still resume."""

import json
import subprocess
import sys

import pytest

from prhea import checkpoint
from prhea.optim import OPTIMIZERS
from prhea.train import TrainConfig, Trainer

TINY = dict(
    env_id="InvertedPendulum-v5",
    budget=12_000,
    replay_start=100,
    buffer_size=500,
    updates_per_cycle=5,
    checkpoint_every_cycles=4,
)

# config.json's "config" as prhea wrote it before the optimiser settings (commit b6dc3f8)
OLD_FORMAT = {
    "env_id": "InvertedPendulum-v5",
    "seed": 0,
    "budget": 12000,
    "horizon": 20,
    "generations": 5,
    "population_size": None,
    "gamma": 0.99,
    "reward_scale": 0.1,
    "sigma_scale": 0.3,
    "optimizer": "cmaes",
    "buffer_size": 500,
    "replay_start": 100,
    "batch_size": 32,
    "updates_per_cycle": 5,
    "learning_rate": 0.003,
    "rms_decay": 0.99,
    "rms_eps": 1e-05,
    "max_grad_norm": 0.5,
    "max_episode_steps": 1000,
    "checkpoint_every_cycles": 4,
    "checkpoint_every_minutes": 5.0,
}


def run_cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_a_run_saved_in_the_old_config_format_resumes_as_if_uninterrupted(tmp_path):
    # old runs recorded the paper's 1000-step episode limit itself; a new run's None means
    # the env's own time limit, which is 1000 here too, so they train alike (below)
    assert TrainConfig(**OLD_FORMAT) == TrainConfig(**TINY, max_episode_steps=1000)
    straight = Trainer.create(TrainConfig(**TINY), tmp_path / "straight", threads=1)
    straight.run()
    stopped = Trainer.create(TrainConfig(**TINY), tmp_path / "old", threads=1)
    stopped.run(stop_after_cycles=9)
    path = tmp_path / "old" / "config.json"
    payload = json.loads(path.read_text())
    payload["config"] = OLD_FORMAT
    path.write_text(json.dumps(payload, indent=2))
    resumed = Trainer.resume(tmp_path / "old", threads=1)
    assert resumed.config.planner_config() == straight.config.planner_config()
    resumed.run()
    assert resumed.counters.sim_steps == straight.counters.sim_steps
    header, _ = checkpoint.load(tmp_path / "old")
    straight_header, _ = checkpoint.load(tmp_path / "straight")
    assert header["counters"]["episode_return"] == straight_header["counters"]["episode_return"]
    assert header["rng"] == straight_header["rng"]


CLI_SETTINGS = [[f"--optimizer={name}"] for name in OPTIMIZERS] + [
    ["--optimizer=cmaes", "--knots=4"],
    ["--optimizer=icem", "--knots=5", "--interpolation=cubic", "--elites=3", "--noise-beta=1"],
    ["--optimizer=mppi", "--knots=3", "--interpolation=linear", "--temperature=0.5"],
]


@pytest.mark.parametrize("options", CLI_SETTINGS, ids=[" ".join(o) for o in CLI_SETTINGS])
def test_cli_trains_with_every_optimizer(tmp_path, options):
    run = tmp_path / "run"
    result = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "3000", "--replay-start", "100",
        "--buffer-size", "500", "--updates-per-cycle", "5", "--out", str(run), "--no-progress",
        *options,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = json.loads((run / "config.json").read_text())["config"]
    for option in options:
        name, value = option.removeprefix("--").split("=")
        saved = config[name.replace("-", "_")]
        assert str(saved) == value or saved == float(value), (name, saved)
    header, _ = checkpoint.load(run)
    assert header["counters"]["sim_steps"] >= 3000


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        (["--temperature", "0.5"], "--temperature is an option of mppi, not of cmaes"),
        (["--optimizer", "icem", "--elites", "0"], "elites must be >= 1"),
        # InvertedPendulum, H = 20: NP = 4 + floor(3 ln 20) = 12 samples a generation
        (["--optimizer", "icem", "--elites", "12"], "elites (12) must be below the population"),
        (["--interpolation", "cubic"], "--interpolation needs --knots"),
        (["--knots", "30"], "knots must be between 1 and the horizon 20"),
        (["--optimizer", "mppi", "--temperature", "nan"], "--temperature"),
    ],
)
def test_cli_refuses_bad_optimizer_options_in_one_line(tmp_path, options, needle):
    for command in (
        ["train", "InvertedPendulum-v5", "--budget", "100", "--out", str(tmp_path / "r")],
        ["play", "InvertedPendulum-v5", "--max-steps", "1"],
        ["bench", "InvertedPendulum-v5", "--states", "1"],
    ):
        result = run_cli(*command, *options)
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert needle in result.stderr
    assert not (tmp_path / "r" / "config.json").exists()
