"""Env keyword arguments from the CLI and from grids, recorded and used again."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from prhea.play import replay_return

# frame_skip 5 instead of Hopper's 4: every reward differs from the default env's
KWARGS = ["frame_skip:5", "healthy_z_range:(0.5,2.0)"]


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=600
    )


def test_play_records_env_kwargs_and_replay_uses_them(tmp_path):
    result = run_cli(
        "play", "Hopper-v5", "--env-kwargs", *KWARGS, "--max-steps", "6", "--horizon", "3",
        "--generations", "2", "--json", "--save-trajectories", str(tmp_path), "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    played = json.loads(result.stdout)
    assert played["env_kwargs"] == {"frame_skip": 5, "healthy_z_range": [0.5, 2.0]}
    (path,) = tmp_path.glob("*.npz")
    with np.load(path, allow_pickle=False) as f:
        assert json.loads(str(f["env_kwargs"])) == played["env_kwargs"]
    replayed, saved = replay_return(path)
    assert replayed == pytest.approx(saved, abs=1e-9)
    default = tmp_path / "default.npz"  # the same actions in the default env score otherwise
    with np.load(path, allow_pickle=False) as f:
        np.savez(default, **{k: f[k] for k in f.files if k != "env_kwargs"})
    assert replay_return(default)[0] != pytest.approx(saved, abs=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        (["nope:1"], "cannot make Hopper-v5 with nope=1"),
        (["xml_file:/no/such.xml"], "cannot make Hopper-v5 with xml_file='/no/such.xml'"),
        (["frame_skip"], "expected KEY:VALUE"),
        (["frame_skip:0"], "cannot make Hopper-v5 with frame_skip=0 (ZeroDivisionError"),
        (["healthy_z_range:5"], "Hopper-v5's settings do not fit its task"),
    ],
)
def test_bad_env_kwargs_get_one_line(kwargs, needle):
    result = run_cli("play", "Hopper-v5", "--env-kwargs", *kwargs, "--max-steps", "2")
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert needle in result.stderr


def test_train_records_env_kwargs_and_resume_uses_them(tmp_path):
    from prhea.train import Trainer

    out = tmp_path / "run"
    result = run_cli(
        "train", "Hopper-v5", "--env-kwargs", *KWARGS, "--budget", "3000", "--horizon", "3",
        "--replay-start", "50", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = json.loads((out / "config.json").read_text())["config"]
    assert config["env_kwargs"] == {"frame_skip": 5, "healthy_z_range": [0.5, 2.0]}
    trainer = Trainer.resume(out, threads=1)
    try:
        assert trainer.env.unwrapped.frame_skip == 5
        assert trainer.model.frame_skip == 5
    finally:
        trainer.close()
    changed = run_cli("train", "--resume", str(out), "--env-kwargs", "frame_skip:4")
    assert changed.returncode == 2 and "--env-kwargs" in changed.stderr
    same = run_cli(
        "train", "--resume", str(out), "--env-kwargs", "healthy_z_range:(0.5,2.0)",
        "frame_skip:5", "--budget", "4000", "--no-progress",
    )  # fmt: skip
    assert same.returncode == 0, same.stderr  # the saved values, in another order
    # p-RHEA plays in the env its networks were trained in, unless told otherwise
    from prhea.config import PlannerConfig
    from prhea.evaluate import PlannerAgent

    agent = PlannerAgent("Hopper-v5", PlannerConfig(horizon=3, generations=2), out, threads=1)
    try:
        assert agent.env.unwrapped.frame_skip == 5
    finally:
        agent.close()
    play = ["play", "Hopper-v5", "--algo", "prhea", "--checkpoint", str(out), "--max-steps", "1"]
    saved = tmp_path / "trajectories"
    played = run_cli(*play, "--horizon", "3", "--json", "--save-trajectories", str(saved))
    assert played.returncode == 0, played.stderr
    assert "trained in (--env-kwargs frame_skip:5 healthy_z_range:[0.5, 2.0])" in played.stderr
    # the trajectory and the result record the env it played in, and replay in it
    assert json.loads(played.stdout)["env_kwargs"] == config["env_kwargs"]
    (path,) = saved.glob("*.npz")
    replayed, recorded = replay_return(path)
    assert replayed == pytest.approx(recorded, abs=1e-9)
    other = run_cli(*play, "--horizon", "3", "--no-progress", "--env-kwargs", "frame_skip:4")
    assert other.returncode == 0, other.stderr
    assert "warning: the networks were trained with --env-kwargs frame_skip:5" in other.stderr


def test_grid_env_kwargs_reach_the_jobs_and_their_trajectories(tmp_path):
    from prhea.experiment import load_grid, run_experiment

    grid = tmp_path / "grid.toml"
    grid.write_text(
        "tasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 4\n"
        "env_kwargs = { 'Hopper-v5' = { frame_skip = 5 } }\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 3\ngenerations = 1\n"
    )
    (result,) = run_experiment(load_grid(grid), tmp_path / "exp", workers=1)
    assert result["env_kwargs"] == {"frame_skip": 5}
    job = tmp_path / "exp" / "Hopper-v5" / "r" / "seed0"
    assert json.loads((job / "job.json").read_text())["env_kwargs"] == {"frame_skip": 5}
    replayed, saved = replay_return(job / "episodes" / "episode0.npz")
    assert replayed == pytest.approx(saved, abs=1e-9)


def test_a_model_file_edited_in_place_is_noticed_by_a_grid_and_a_resume(tmp_path):
    # a relative xml_file is the user's file here, not one of Gymnasium's assets; editing it
    # under the same name changes the physics, which neither a grid job nor a run may mix in
    import gymnasium

    assets = __import__("pathlib").Path(gymnasium.__file__).parent / "envs/mujoco/assets"
    (tmp_path / "my_hopper.xml").write_text((assets / "hopper.xml").read_text())
    grid = tmp_path / "g.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        "env_kwargs = { 'Hopper-v5' = { xml_file = 'my_hopper.xml' } }\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n"
    )

    def cli(*args):
        return subprocess.run(
            [sys.executable, "-m", "prhea", *args],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=tmp_path,
        )

    assert cli("experiment", "g.toml", "--no-progress").returncode == 0
    trained = cli(
        "train", "Hopper-v5", "--env-kwargs", "xml_file:my_hopper.xml", "--budget", "300",
        "--horizon", "2", "--replay-start", "20", "--out", "run", "--no-progress",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    xml = tmp_path / "my_hopper.xml"
    xml.write_text(xml.read_text() + "<!-- edited: any change of the file counts -->\n")
    again = cli("experiment", "g.toml", "--no-progress")
    assert again.returncode == 2 and "Traceback" not in again.stderr
    assert "Hopper-v5/r/seed0: the file xml_file names was edited since the job ran" in (
        again.stderr
    )
    resumed = cli("train", "--resume", "run", "--budget", "600", "--no-progress")
    assert resumed.returncode == 2 and "Traceback" not in resumed.stderr
    # the run recorded the file's absolute path, so that a resume elsewhere finds it
    assert f"run trained with xml_file '{xml}', which was edited" in resumed.stderr
    played = cli(
        "play", "Hopper-v5", "--algo", "prhea", "--checkpoint", "run", "--max-steps", "1",
        "--no-progress",
    )  # fmt: skip
    assert played.returncode == 0, played.stderr  # it plays, and says the model changed
    assert f"warning: xml_file '{xml}' was edited (or removed) since the networks" in (
        played.stderr
    )


def test_bench_of_a_checkpoint_times_the_env_and_optimiser_it_trained_with(tmp_path):
    # frame_skip 5: without the run's env kwargs, bench timed the default env (frame_skip 4)
    out = tmp_path / "run"
    trained = run_cli(
        "train", "Swimmer-v5", "--env-kwargs", "frame_skip:5", "--optimizer", "mppi",
        "--budget", "300", "--horizon", "3", "--replay-start", "20", "--out", str(out),
        "--no-progress",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    result = run_cli(
        "bench", "Swimmer-v5", "--checkpoint", str(out), "--states", "1", "--generations", "1",
        "--threads", "1", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["optimizer"] == "mppi"
    assert "timing in the env the networks trained in (--env-kwargs frame_skip:5)" in (
        result.stderr
    )


def test_a_cluster_node_finds_a_relative_model_file_as_the_grid_does_and_refuses_another(
    tmp_path, monkeypatch
):
    # A Ray cluster's task runs in a folder of its node: a relative xml_file is the grid's
    # file (relative to where the grid runs), and a node whose file differs refuses the job
    # rather than play another model under the grid's name
    import gymnasium

    from prhea.experiment import _origin, _run_job_portable
    from prhea.grid import jobs_of, load_grid

    assets = __import__("pathlib").Path(gymnasium.__file__).parent / "envs/mujoco/assets"
    grid_dir = tmp_path / "grid"
    grid_dir.mkdir()
    (grid_dir / "my_hopper.xml").write_text((assets / "hopper.xml").read_text())
    (grid_dir / "g.toml").write_text(
        "name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        "env_kwargs = { 'Hopper-v5' = { xml_file = 'my_hopper.xml' } }\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n"
    )
    monkeypatch.chdir(grid_dir)
    (job,) = jobs_of(load_grid(grid_dir / "g.toml"))
    origin = _origin(job)
    node = tmp_path / "node"  # the node's own working directory, without the file
    node.mkdir()
    monkeypatch.chdir(node)
    outcome, files = _run_job_portable(job, {}, 1, origin)
    assert not isinstance(outcome, BaseException), outcome
    assert outcome["episodes"][0]["length"] == 2 and "results.json" in files
    assert os.getcwd() == str(node)

    (grid_dir / "my_hopper.xml").write_text((assets / "hopper.xml").read_text() + "<!-- -->\n")
    outcome, files = _run_job_portable(job, {}, 1, origin)
    assert isinstance(outcome, Exception) and "results.json" not in files
    assert str(outcome).startswith(
        f"xml_file {grid_dir / 'my_hopper.xml'} is not the grid's file on the Ray node "
    )
    (grid_dir / "my_hopper.xml").unlink()
    outcome, _ = _run_job_portable(job, {}, 1, origin)
    assert " is missing on the Ray node " in str(outcome)
