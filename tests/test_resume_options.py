"""`prhea train --resume RUN_DIR` continues the saved run; options that would change it fail."""

import io
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=600
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "run"
    made = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "3000", "--replay-start", "100",
        "--seed", "1", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    return out


def test_options_that_conflict_with_the_saved_run_are_named(run_dir):
    config = (run_dir / "config.json").read_bytes()
    result = run_cli(
        "train", "Walker2d-v5", "--resume", str(run_dir), "--horizon", "5", "--seed", "9",
        "--no-progress",
    )  # fmt: skip
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    for named in (
        "ENV_ID Walker2d-v5 (the run has InvertedPendulum-v5)",
        "--horizon 5 (the run has 20)",
        "--seed 9 (the run has 1)",
    ):
        assert named in result.stderr
    assert (run_dir / "config.json").read_bytes() == config


def test_options_equal_to_the_saved_run_the_budget_and_the_cadence_may_be_given(run_dir):
    steps = json.loads((run_dir / "config.json").read_text())["config"]["budget"]
    result = run_cli(
        "train", "--resume", str(run_dir), "--seed", "1", "--horizon", "20",
        "--budget", str(steps + 2000), "--threads", "1", "--checkpoint-every", "3",
        "--checkpoint-minutes", "0.5", "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = json.loads((run_dir / "config.json").read_text())["config"]
    assert config["budget"] == steps + 2000
    # the new cadence is the run's from now on
    assert (config["checkpoint_every_cycles"], config["checkpoint_every_minutes"]) == (3, 0.5)


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [("generations", 7, "generations 5 -> 7"), ("env_kwargs", "abc", 'env_kwargs {} -> "abc"')],
)
def test_a_config_json_edited_by_hand_is_refused_on_resume(run_dir, tmp_path, key, value, shown):
    # the checkpoint records the run's settings: an edited config.json would have the run go
    # on with settings it never trained with (env_kwargs "abc" was a traceback)
    edited = tmp_path / "run"
    shutil.copytree(run_dir, edited)
    payload = json.loads((edited / "config.json").read_text())
    payload["config"][key] = value
    (edited / "config.json").write_text(json.dumps(payload))
    result = run_cli("train", "--resume", str(edited), "--no-progress")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert f"config.json does not match the run its checkpoint recorded ({shown})" in line


def _without_recorded(run_dir, tmp_path, key):
    """A copy of the run whose checkpoint records no `key`, as one of a prhea version from
    before the setting existed."""
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    with np.load(copy / "checkpoint.npz", allow_pickle=False) as f:
        arrays = {name: f[name] for name in f.files}
    header = json.loads(arrays["header"].tobytes().decode())
    del header["config"][key]
    arrays["header"] = np.frombuffer(json.dumps(header, sort_keys=True).encode(), np.uint8)
    np.savez(copy / "checkpoint.npz", **arrays)
    return copy


def test_a_setting_one_side_lacks_counts_as_its_default(run_dir, tmp_path):
    # a run recorded before --value-target-steps existed trained with the paper's targets:
    # a config.json that adds the option by hand is refused, one at the default resumes
    old = _without_recorded(run_dir, tmp_path, "value_target_steps")
    payload = json.loads((old / "config.json").read_text())
    payload["config"]["value_target_steps"] = 100
    (old / "config.json").write_text(json.dumps(payload))
    result = run_cli("train", "--resume", str(old), "--no-progress")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert "does not match the run its checkpoint recorded (value_target_steps null -> 100)" in (
        line
    )
    payload["config"]["value_target_steps"] = None
    (old / "config.json").write_text(json.dumps(payload))
    steps = payload["config"]["budget"]
    resumed = run_cli(
        "train", "--resume", str(old), "--budget", str(steps + 500), "--threads", "1",
        "--no-progress",
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    # and a setting removed from config.json by hand stands for the default, not the run's
    payload = json.loads((run_dir / "config.json").read_text())
    del payload["config"]["replay_start"]
    edited = tmp_path / "edited"
    shutil.copytree(run_dir, edited)
    (edited / "config.json").write_text(json.dumps(payload))
    result = run_cli("train", "--resume", str(edited), "--no-progress")
    assert result.returncode == 2
    assert "(replay_start 100 -> " in result.stderr


def test_a_budget_below_the_steps_done_is_refused(run_dir):
    result = run_cli("train", "--resume", str(run_dir), "--budget", "10", "--no-progress")
    assert result.returncode == 2
    assert "--budget 10 is below the" in result.stderr and "simulator steps" in result.stderr


def test_a_finished_run_given_its_own_budget_has_nothing_left_to_do(tmp_path):
    # a run stops at the end of the cycle that reaches its budget, a little past it (the
    # grid resumes a finished training with the job's budget before it plays)
    out = tmp_path / "run"
    made = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "3000", "--replay-start", "100",
        "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    before = (out / "checkpoint.npz").read_bytes()
    result = run_cli("train", "--resume", str(out), "--budget", "3000", "--no-progress")
    assert result.returncode == 0, result.stderr
    with np.load(out / "checkpoint.npz") as a, np.load(io.BytesIO(before)) as b:
        steps = [json.loads(f["header"].tobytes())["counters"]["sim_steps"] for f in (a, b)]
        assert steps[0] == steps[1] > 3000  # past its budget, and it trained no further
        params = [k for k in a.files if k.startswith("params/")]
        assert params and all(np.array_equal(a[k], b[k]) for k in params)


def test_help_lists_what_a_resume_may_change():
    result = run_cli("train", "--help")
    text = " ".join(result.stdout.split())
    assert (
        "only --budget (no less than the steps done), --threads, --learner, --checkpoint-every "
        "and --checkpoint-minutes may change"
    ) in text
