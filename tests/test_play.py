"""`prhea play`: JSON output, saved trajectories that replay exactly, determinism, all 8 tasks."""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prhea.config import PlannerConfig
from prhea.planner import Planner
from prhea.play import play_episode, replay_return
from prhea.sim import make_env, make_forward_model

PRETRAINED = Path(__file__).resolve().parents[1] / "src" / "prhea" / "pretrained"


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=600
    )


def test_json_and_saved_trajectories_replay_exactly(env_id, tmp_path):
    result = run_cli(
        "play", env_id, "--horizon", "5", "--generations", "2", "--max-steps", "25",
        "--episodes", "2", "--seed", "4", "--json", "--save-trajectories", str(tmp_path),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # stdout holds one JSON object and nothing else
    assert report["env"] == env_id and report["algo"] == "rhea"
    assert (report["horizon"], report["generations"]) == (5, 2)
    assert [e["seed"] for e in report["episodes"]] == [4, 5]
    scores = [e["return"] for e in report["episodes"]]
    assert np.isclose(report["mean"], np.mean(scores)) and np.isclose(report["std"], np.std(scores))
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 2
    for episode, path in zip(report["episodes"], files, strict=True):
        with np.load(path, allow_pickle=False) as f:
            assert str(f["env_id"]) == env_id and int(f["seed"]) == episode["seed"]
            assert f["actions"].shape == (episode["length"], make_env(env_id).action_space.shape[0])
            assert f["rewards"].shape == (episode["length"],)
        replayed, saved = replay_return(path)
        assert abs(replayed - episode["return"]) <= 1e-6
        assert abs(saved - episode["return"]) <= 1e-6


def test_same_seed_same_actions(env_id):
    env = make_env(env_id)
    model = make_forward_model(env, threads=2)
    config = PlannerConfig(horizon=4, generations=2)
    first, second = (
        play_episode(env, Planner(model, config, np.random.default_rng(3)), 3, 6).actions
        for _ in range(2)
    )
    np.testing.assert_array_equal(first, second)


def test_human_output_has_a_summary_and_a_progress_bar():
    # long enough (about a second) for the bar to refresh at least once
    result = run_cli(
        "play", "Hopper-v5", "--horizon", "10", "--generations", "5", "--max-steps", "30"
    )
    assert result.returncode == 0, result.stderr
    assert "Hopper-v5 rhea H=10 NG=5 NP=14 cmaes: return" in result.stdout
    assert "sim_steps_s" in result.stderr  # the tqdm bar's sim-steps/s field


@pytest.mark.parametrize("command", ["play", "bench"])
def test_help_explains_every_option(command):
    result = run_cli(command, "--help")
    assert result.returncode == 0
    for option in ("--horizon", "--generations", "--threads", "--seed", "--json"):
        assert option in result.stdout


def test_video_records_the_first_episode(tmp_path):
    video = tmp_path / "ip.mp4"
    result = run_cli(
        "play", "InvertedPendulum-v5", "--horizon", "4", "--generations", "2",
        "--max-steps", "6", "--video", str(video), "--json",
    )  # fmt: skip
    if result.returncode == 2 and "offscreen rendering failed" in result.stderr:
        pytest.skip("no OpenGL backend on this machine: " + result.stderr.strip())
    assert result.returncode == 0, result.stderr
    import imageio.v3 as iio

    frames = iio.imread(video)
    steps = json.loads(result.stdout)["episodes"][0]["length"]
    assert frames.shape[0] == steps + 1  # the reset frame and one per step
    assert frames.std() > 1  # not a blank image
    again = run_cli(
        "play", "InvertedPendulum-v5", "--horizon", "4", "--generations", "2",
        "--max-steps", "6", "--video", str(video), "--no-progress",
    )  # fmt: skip
    assert f"prhea: video of episode 1 written to {video}" in again.stderr


@pytest.mark.parametrize("backend", ["osmesa", "glfw", "glx"])
def test_a_gl_backend_that_fails_gives_one_line_that_names_the_others(tmp_path, backend):
    # the half-made viewer and GL context used to print their destructors' tracebacks after
    # the error, GLFW its warnings before it, and the hint named the backend that failed
    env = {**os.environ, "MUJOCO_GL": backend, "DISPLAY": ""}
    result = subprocess.run(
        [sys.executable, "-m", "prhea", "play", "InvertedPendulum-v5", "--horizon", "2",
         "--generations", "1", "--max-steps", "2", "--video", str(tmp_path / "v.mp4"),
         "--no-progress"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    if result.returncode == 0:
        pytest.skip(f"MUJOCO_GL={backend} renders on this machine")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("prhea: error: offscreen rendering failed ("), (
        result.stderr
    )
    assert f"MUJOCO_GL={backend} " not in lines[0].split("); try ")[-1]
    assert not (tmp_path / "v.mp4").exists()


FOLLOW_SCRIPT = """
import sys
from pathlib import Path
import gymnasium as gym, imageio.v3 as iio, numpy as np
from prhea.play import NoRenderingError, VideoRecorder
kwargs = {"xml_file": sys.argv[2]} if len(sys.argv) > 2 else {}
env = gym.make("Hopper-v5", render_mode="rgb_array", width=160, height=120, **kwargs)
env.reset(seed=0)
recorder = VideoRecorder(env, Path(sys.argv[1]))
try:
    recorder()
    for _ in range(100):
        env.unwrapped.data.qpos[0] += 0.05  # slide the hopper 5 m forward
        env.step(np.zeros(3))
        recorder()
except NoRenderingError as exc:
    print(exc)
    sys.exit(3)
recorder.close()
frames = iio.imread(sys.argv[1]).astype(int)
orange = (frames[..., 0] - frames[..., 2]) > 60  # the robot's colour, not the floor's
print(orange[0].sum(), orange[-1].sum())
"""


@pytest.mark.parametrize("camera", ["the model's track camera", "no camera"])
def test_videos_follow_a_robot_that_walks_away(tmp_path, camera):
    model = []
    if camera == "no camera":  # a robot of one's own: the free camera tracks its root body
        xml = Path(gym.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"
        text = "".join(line for line in xml.open() if "<camera" not in line)
        assert text != xml.read_text()
        (tmp_path / "hopper.xml").write_text(text)
        model = [str(tmp_path / "hopper.xml")]
    result = subprocess.run(
        [sys.executable, "-c", FOLLOW_SCRIPT, str(tmp_path / "h.mp4"), *model],
        capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"},
    )  # fmt: skip
    if result.returncode == 3:
        pytest.skip("no OpenGL backend on this machine: " + result.stdout.strip())
    assert result.returncode == 0, result.stderr
    first, last = map(int, result.stdout.split())
    assert first > 50  # the robot is in the first frame
    assert last > first / 2  # and still in view 5 m later (a fixed camera shows only floor)


def test_pretrained_priors_ship_with_the_package():
    result = run_cli(
        "play", "Hopper-v5", "--algo", "prhea", "--checkpoint", "pretrained",
        "--max-steps", "30", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    episode = json.loads(result.stdout)["episodes"][0]
    assert episode["length"] == 30  # a trained hopper does not fall in its first 30 steps
    assert episode["return"] > 30  # more than the healthy reward alone: it moves forward
    # a MuJoCo task that no prior is made for: the error lists the ones that ship
    missing = run_cli("play", "Reacher-v5", "--algo", "prhea", "--checkpoint", "pretrained")
    shipped = sorted(p.stem for p in PRETRAINED.glob("*.npz"))
    assert missing.returncode == 2, missing.stderr
    assert f"no pretrained prior for Reacher-v5; shipped: {', '.join(shipped)}" in missing.stderr


def test_play_says_when_the_networks_were_saved_where_the_arithmetic_differs(tmp_path):
    # a seed's returns depend on the BLAS kernels (OpenBLAS picks them per CPU): a user
    # comparing with numbers measured elsewhere is told, with the kernels to pick
    from prhea.checkpoint import numerics

    with np.load(PRETRAINED / "Hopper-v5.npz") as f:
        arrays = dict(f)
    header = json.loads(arrays["header"].tobytes())
    for name, blas in (("here", numerics()["blas"]), ("elsewhere", ["openblas Elsewhere"])):
        header["numerics"] = {**numerics(), "blas": blas}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
        np.savez(tmp_path / f"{name}.npz", **arrays)
        result = run_cli(
            "play", "Hopper-v5", "--algo", "prhea", "--checkpoint", str(tmp_path / f"{name}.npz"),
            "--max-steps", "2", "--threads", "1", "--json",
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        json.loads(result.stdout)  # the note is on stderr only
        noted = "saved where the arithmetic differs (blas openblas Elsewhere there" in result.stderr
        assert noted == (name == "elsewhere"), result.stderr
    assert "OPENBLAS_CORETYPE=Elsewhere runs that machine's BLAS kernels here" in result.stderr


def test_play_warns_when_the_networks_never_learned(tmp_path):
    # a budget spent before replay_start samples leaves the initial networks
    run = tmp_path / "run"
    trained = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "10", "--out", str(run), "--no-progress",
        "--threads", "1",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    warning = "warning: these networks never learned"
    for checkpoint, warned in ((str(run), True), ("pretrained", False)):
        result = run_cli(
            "play", "InvertedPendulum-v5", "--algo", "prhea", "--checkpoint", checkpoint,
            "--max-steps", "2", "--threads", "1", "--no-progress",
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        assert (warning in result.stderr) == warned, result.stderr


def test_prhea_plays_with_the_optimiser_and_knots_its_networks_trained_with(tmp_path):
    run = tmp_path / "run"
    trained = run_cli(
        "train", "InvertedPendulum-v5", "--optimizer", "icem", "--elites", "3", "--knots", "2",
        "--interpolation", "linear", "--horizon", "4", "--budget", "300", "--replay-start",
        "20", "--out", str(run), "--no-progress", "--gamma", "0.9", "--reward-scale", "0.5",
        "--value-weight", "0.5",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    play = ["play", "InvertedPendulum-v5", "--algo", "prhea", "--checkpoint", str(run)]
    result = run_cli(*play, "--max-steps", "2", "--json")
    assert result.returncode == 0, result.stderr
    played = json.loads(result.stdout)
    assert (played["optimizer"], played["knots"], played["interpolation"]) == ("icem", 2, "linear")
    # V was trained on targets of this discount and scale: the fitness keeps them
    assert (played["gamma"], played["reward_scale"], played["value_weight"]) == (0.9, 0.5, 0.5)
    assert (
        "prhea: planning as the networks were trained (--optimizer icem --elites 3 --knots 2 "
        "--interpolation linear --gamma 0.9 --reward-scale 0.5 --value-weight 0.5); options "
        "given here win"
    ) in result.stderr
    assert played["horizon"] == 20  # H stays the play's own, and the notice says so
    assert (
        "the networks were trained with --horizon 4; this plans with --horizon 20 "
        "--generations 5 (give --horizon 4 to plan as trained)"
    ) in result.stderr
    # options given win, and a choice of optimiser takes none of the trained one's settings
    result = run_cli(
        *play, "--max-steps", "2", "--json", "--optimizer", "mppi", "--knots", "3", "--gamma",
        "0.9", "--reward-scale", "0.5", "--value-weight", "0.5", "--horizon", "4",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    played = json.loads(result.stdout)
    assert (played["optimizer"], played["knots"], played["interpolation"]) == ("mppi", 3, "zero")
    assert "networks were trained" not in result.stderr
    # a run whose config.json cannot be read does not fall back to the defaults quietly
    (run / "config.json").write_text("{")
    result = run_cli(*play, "--max-steps", "2")
    assert result.returncode == 2 and "config.json is unreadable" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_the_examples_own_task_plays_through_its_env_copies():
    # examples/swing_task.py, the README's task of one's own: a module that registers a
    # MujocoEnv with its own XML, planned exactly through copies of the env
    root = Path(__file__).parents[1]
    result = subprocess.run(
        [sys.executable, "-m", "prhea.cli", "play", "swing_task:Swing-v0", "--max-steps", "3",
         "--generations", "2", "--threads", "1", "--json"],
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "PYTHONPATH": str(root / "examples")},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    played = json.loads(result.stdout)
    assert played["backend"] == "env-copy" and played["episodes"][0]["length"] == 3
    assert -1.1 * 3 <= played["mean"] <= -0.8 * 3  # the pole starts hanging: height near -1


def test_a_partial_episode_from_before_a_planner_field_is_continued(tmp_path):
    # a partial episode saved before PlannerConfig had a field (value_weight) holds no such
    # key; it was played with the field's default, so that default must match it and
    # another value must not
    import dataclasses

    from prhea.checkpoint import CheckpointError
    from prhea.config import PlannerConfig
    from prhea.evaluate import PlannerAgent, load_partial, save_partial
    from prhea.play import PartialEpisode

    path = tmp_path / "episode0.partial.npz"
    empty = PartialEpisode(seed=3, actions=np.zeros((0, 1)), rewards=np.zeros(0), sim_steps=0,
                           wall_s=0.0, planner_state={})  # fmt: skip
    with PlannerAgent("InvertedPendulum-v5", PlannerConfig(horizon=2, generations=1)) as agent:
        old = agent.setup()
        del old["planner"]["value_weight"]
        save_partial(path, empty, np.random.default_rng(0), old)
        assert load_partial(path, 3, np.random.default_rng(1), agent.setup()).sim_steps == 0
        agent.config = dataclasses.replace(agent.config, value_weight=0.5)
        with pytest.raises(CheckpointError, match="played with other settings"):
            load_partial(path, 3, np.random.default_rng(1), agent.setup())


def test_a_max_steps_beyond_the_envs_time_limit_is_noted_and_reported_as_played():
    # the env's TimeLimit truncates first: the output says the steps an episode could last
    result = run_cli(
        "play", "InvertedPendulum-v5", "--max-steps", "10", "--env-kwargs",
        "max_episode_steps:5", "--generations", "1", "--threads", "1", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    played = json.loads(result.stdout)
    assert (played["max_steps"], played["episodes"][0]["length"]) == (5, 5)
    assert "--max-steps 10 is more than the env's time limit of 5 steps" in result.stderr
