"""PPO as a grid algorithm: trained by Stable-Baselines3, stored without pickle, played on
the planners' env seeds, its trajectories replaying to their returns."""

import json
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from prhea.experiment import load_grid, run_experiment  # noqa: E402
from prhea.play import replay_return  # noqa: E402
from prhea.ppo import (  # noqa: E402
    CHECKPOINT,
    FILENAME,
    ZOO,
    PPOAgent,
    hyperparameters,
    read_progress,
    train_ppo,
)
from prhea.report import write_report  # noqa: E402

GRID = """
name = "ppo-tiny"
tasks = ["Hopper-v5"]
seeds = [0]
episodes = 2
max_steps = 30

[[algos]]
name = "ppo"
algo = "ppo"
budget = 1024
"""


def test_a_ppo_job_trains_plays_and_reports(tmp_path):
    grid_file = tmp_path / "grid.toml"
    grid_file.write_text(GRID)
    out = tmp_path / "exp"
    (result,) = run_experiment(load_grid(grid_file), out, workers=1)
    job = out / "Hopper-v5" / "ppo" / "seed0"
    assert result["kind"] == "ppo" and result["budget"] == 1024
    assert [e["seed"] for e in result["episodes"]] == [10_000, 10_001]  # the planners' seeds
    weights = job / "train" / FILENAME
    with zipfile.ZipFile(weights) as archive:  # npz members are .npy arrays, never pickles
        assert all(name.endswith(".npy") for name in archive.namelist())
    with np.load(weights, allow_pickle=False) as f:
        assert "obs_rms/mean" in f.files and any(k.startswith("policy/") for k in f.files)
    progress = (job / "train" / "progress.csv").read_text().splitlines()
    assert progress[0].startswith("sim_steps,") and len(progress) > 2
    for i, episode in enumerate(result["episodes"]):
        replayed, saved = replay_return(job / "episodes" / f"episode{i}.npz")
        assert replayed == pytest.approx(saved, abs=1e-9) and saved == episode["return"]
    # the stored weights play the same episode again: the policy is deterministic
    agent = PPOAgent("Hopper-v5", job / "train")
    again = agent.play(10_000, 30)
    agent.close()
    assert again.score == result["episodes"][0]["return"]
    write_report(out, with_videos=False)
    table = (out / "tables.md").read_text()
    assert "| task | ppo |" in table and "PPO (Stable-Baselines3" in table
    # 1,024 env steps are not the paper's PPO2 (1M): its column says so and names the job
    assert "| not the paper's settings (this grid's ppo) | 2316 +- 796 |" in table


def test_the_zoo_hyperparameters_cover_the_paper_tasks():
    assert set(ZOO) == {
        "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "InvertedPendulum-v5",
        "InvertedDoublePendulum-v5", "Swimmer-v5", "Walker2d-v5",
    }  # fmt: skip
    hopper = hyperparameters("Hopper-v5")
    assert hopper["n_steps"] == 512 and hopper["gamma"] == 0.999 and hopper["batch_size"] == 32
    hopper["gamma"] = 0.5  # a copy: the table itself is not changed
    assert ZOO["Hopper-v5"]["gamma"] == 0.999


def test_weights_of_another_task_are_refused(tmp_path):
    from prhea.checkpoint import CheckpointError

    path = tmp_path / FILENAME
    np.savez(path, header=np.frombuffer(json.dumps({"format": "x"}).encode(), np.uint8))
    with pytest.raises(CheckpointError, match="no PPO weights for Hopper-v5"):
        PPOAgent("Hopper-v5", path)


# Small settings, so that a test runs many rollouts in seconds; Ant's observation reads
# contact forces and its reward a position MuJoCo derived in the step before; Swimmer's two
# envs step side by side (in episodes cut to 100 steps).
SMALL = {"n_steps": 64, "batch_size": 32, "n_epochs": 2}
RESUMED = [
    ("Hopper-v5", SMALL, 640, {}),
    ("Ant-v5", {**SMALL, "n_epochs": 1}, 384, {}),
    ("Swimmer-v5", {**SMALL, "n_envs": 2}, 768, {"max_episode_steps": 100}),
]


def _weights(run_dir):
    with np.load(run_dir / FILENAME, allow_pickle=False) as f:
        return {k: f[k] for k in f.files if k != "header"}


def _rows_but_wall(run_dir):
    rows = read_progress(run_dir / "progress.csv")
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def _assert_same_training(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for name in wa:
        np.testing.assert_array_equal(wa[name], wb[name], err_msg=name)
    assert _rows_but_wall(a) == _rows_but_wall(b) and len(_rows_but_wall(a)) >= 3


@pytest.mark.parametrize(("env_id", "overrides", "budget", "env_kwargs"), RESUMED)
def test_a_stopped_ppo_training_resumes_to_the_same_weights(
    tmp_path, env_id, overrides, budget, env_kwargs
):
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    settings = {"overrides": overrides, "env_kwargs": env_kwargs}
    assert train_ppo(env_id, 3, budget, whole, **settings)
    signalled = []

    def stop_once(steps):  # SIGTERM as the grid sends it, mid-rollout and mid-episode
        if steps > budget // 2 and not signalled:
            signalled.append(steps)
            signal.raise_signal(signal.SIGTERM)

    assert not train_ppo(env_id, 3, budget, stopped, progress=stop_once, **settings)
    assert (stopped / CHECKPOINT).exists() and not (stopped / FILENAME).exists()
    assert train_ppo(env_id, 3, budget, stopped, **settings)
    assert not (stopped / CHECKPOINT).exists()  # the weights are the result; it is removed
    _assert_same_training(whole, stopped)


def test_a_killed_ppo_training_resumes_from_its_last_checkpoint(tmp_path):
    env_id, overrides, budget, _ = RESUMED[0]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert train_ppo(env_id, 4, budget, whole, overrides=overrides)

    class KilledError(Exception):
        pass

    def kill(steps):
        if steps == 300:
            raise KilledError

    # a checkpoint at every rollout's start; the kill comes 44 steps after the last one, so
    # the progress rows written since are dropped and written again
    with pytest.raises(KilledError):
        train_ppo(env_id, 4, budget, killed, progress=kill, overrides=overrides,
                  checkpoint_every_s=0)  # fmt: skip
    assert train_ppo(env_id, 4, budget, killed, overrides=overrides)
    _assert_same_training(whole, killed)


def test_a_ppo_training_leaves_nothing_in_the_temp_folder(tmp_path, monkeypatch):
    import tempfile

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))  # SB3 logs to tempdir/SB3-<time>
    env_id, overrides, _, _ = RESUMED[0]
    assert train_ppo(env_id, 0, 128, tmp_path / "run", overrides=overrides)
    # (PyTorch makes a torchinductor_<user> folder there once per process, not per run)
    assert list(temp.glob("SB3-*")) == []


def test_a_checkpoint_of_other_settings_is_refused(tmp_path):
    from prhea.checkpoint import CheckpointError

    env_id, overrides, budget, _ = RESUMED[0]

    def stop_early(steps):
        if steps == 70:
            signal.raise_signal(signal.SIGINT)

    assert not train_ppo(env_id, 0, budget, tmp_path, progress=stop_early, overrides=overrides)
    with pytest.raises(CheckpointError, match="other settings \\(seed\\); remove it"):
        train_ppo(env_id, 1, budget, tmp_path, overrides=overrides)


def test_a_ppo_job_on_a_task_the_zoo_does_not_tune_is_named(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['Pusher-v5', 'Hopper-v5']\nseeds = [0]\nepisodes = 1\n"
        "[[algos]]\nname = 'ppo'\nalgo = 'ppo'\n"
    )
    result = subprocess.run(
        [sys.executable, "-m", "prhea", "experiment", str(grid), "--status", "--out",
         str(tmp_path / "exp")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    notes = [line for line in result.stderr.splitlines() if line.startswith("prhea: note:")]
    assert notes == [
        "prhea: note: RL Baselines3 Zoo has no PPO settings for Pusher-v5; its ppo jobs train "
        "with Stable-Baselines3's defaults (n_steps 2048: budgets round up to it)"
    ]


def test_a_ppo_job_trains_on_one_torch_thread_whatever_its_share_of_the_cores(
    tmp_path, monkeypatch
):
    # SB3's numbers differ between thread counts: a grid's PPO result must not depend on
    # how many jobs were pending when it started (cores / workers threads each)
    import torch

    from prhea.experiment import Algo, Job
    from prhea.jobs import KINDS

    asked = []
    monkeypatch.setattr(torch, "set_num_threads", asked.append)
    job = Job("InvertedPendulum-v5", Algo("ppo", "ppo", budget={"*": 64}), 0, 1, 10)
    KINDS["ppo"].train(job, tmp_path, threads=2)
    assert asked == [1]
    # the weights record the training's wall time: the report's job time counts it whole,
    # not only to the last finished training episode
    from prhea.checkpoint import read_header
    from prhea.report import _training_wall

    wall = read_header(tmp_path / "train" / FILENAME)["wall_s"]
    rows = read_progress(tmp_path / "train" / "progress.csv")
    assert wall >= float(rows[-1]["wall_s"]) > 0
    assert _training_wall(tmp_path / "train") == wall
