"""PPO as a grid algorithm: trained by Stable-Baselines3, stored without pickle, played on
the planners' env seeds, its trajectories replaying to their returns."""

import json
import zipfile

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from prhea.experiment import load_grid, run_experiment  # noqa: E402
from prhea.play import replay_return  # noqa: E402
from prhea.ppo import FILENAME, ZOO, PPOAgent, hyperparameters  # noqa: E402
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
    assert "| ppo | paper |" in table and "PPO (Stable-Baselines3" in table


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
