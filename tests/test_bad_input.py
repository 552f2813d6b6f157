"""Bad input gets one clear line and exit status 2, never a traceback."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from prhea.sim import UnsupportedEnvError, make_env, make_forward_model


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["play", "NoSuchEnv-v5"], "unknown environment"),
        (["play", "CartPole-v1"], "no MuJoCo state"),
        (["play", "Hopper-v5", "--horizon", "0"], "--horizon"),
        (["play", "Hopper-v5", "--episodes", "-1"], "--episodes"),
        (["play", "Hopper-v5", "--generations", "abc"], "--generations"),
        (["bench", "NoSuchEnv-v5"], "unknown environment"),
        (["bench", "Hopper-v5", "--training", "/no/such/run"], "no training run to bench"),
        (["bench", "Hopper-v5", "--training", "x", "--horizon", "5"], "--horizon: with --training"),
        (["bench", "Hopper-v5", "--training", "x", "--cycles", "1"], "--cycles"),
        (["bench", "Hopper-v5", "--cycles", "5"], "--cycles: only with --training"),
        (["fly"], "invalid choice"),
        (["play", "foo:bar-v0"], "unknown environment"),
        (["play", "Hopper-v3"], "unknown environment"),  # gymnasium's message spans lines
        (["play", "Hopper-v5", "--sigma-scale", "inf"], "--sigma-scale"),
        (["play", "Hopper-v5", "--value-weight", "0"], "--value-weight is for --algo prhea"),
        (["play", "Hopper-v5", "--value-weight", "-0.5"], "--value-weight: must be a finite"),
        (["train", "Hopper-v5", "--value-weight", "nan"], "--value-weight: must be a finite"),
        (["play", "Hopper-v5", "--threads", "100000"], "--threads"),
        (["play", "Hopper-v5", "--video", "/proc/no/such/dir/v.mp4"], "/proc/no"),
        # refused before the episode is played: an extension the recorder does not write
        (["play", "Hopper-v5", "--max-steps", "1", "--video", "x.avi"], "--video"),
        (
            ["play", "Hopper-v5", "--max-steps", "1", "--video", "README.md/v.mp4"],
            "README.md is a file, not a folder",
        ),
        # seeds are int64 (JAX keys, saved trajectories): refused before any work
        (["play", "Hopper-v5", "--max-steps", "1", "--seed", str(2**63)], "--seed"),
        (
            ["play", "Hopper-v5", "--max-steps", "1", "--seed", str(2**63 - 1), "--episodes", "2"],
            "--seed",
        ),
        (["train", "Hopper-v5", "--budget", "1", "--seed", str(2**63)], "--seed"),
        # MuJoCo's human viewer aborts the process without a display; prhea renders itself
        (["play", "Hopper-v5", "--env-kwargs", "render_mode:human"], "render_mode is not"),
        # which of two values was meant is not for prhea to guess, in one use or two
        (["play", "Hopper-v5", "--env-kwargs", "frame_skip:5", "frame_skip:4"], "given twice"),
        (
            ["play", "Hopper-v5", "--env-kwargs", "frame_skip:5", "--env-kwargs", "frame_skip:4"],
            "frame_skip is given twice",
        ),
        # a literal cut short is not taken for text (a path), which the env then refuses
        (
            ["play", "Hopper-v5", "--env-kwargs", "healthy_z_range:(0.5,"],
            "'(0.5,' is not a whole Python literal",
        ),
        (["experiment", "examples/tiny.toml", "--status", "--force"], "--status runs nothing"),
        (["experiment", "no/such.toml"], "cannot read grid no/such.toml: No such file or dir"),
        # an option of several values that took the positional argument says so
        (
            ["experiment", "--only", "Hopper-v5/*", "examples/tiny.toml"],
            "grid (--only takes every word after it: give the positional arguments first)",
        ),
        (["play", "--env-kwargs", "frame_skip:5", "Hopper-v5"], "give the env id first"),
        # a file is no experiment directory, for --status too (it would show nothing done)
        (["experiment", "examples/tiny.toml", "--status", "--out", "README.md"], "is a file"),
        # iCEM's default of 4 elites, as many as the samples asked for
        (
            ["play", "InvertedPendulum-v5", "--optimizer", "icem", "--population-size", "4"],
            "elites (4) must be below the population size (4 here)",
        ),
        # options that only conflict together, refused before any work
        (
            ["train", "Hopper-v5", "--budget", "1", "--replay-start", "30000"],
            "replay-start (30000) must be between 0 and the buffer size (20000)",
        ),
        (["bench", "Hopper-v5", "--states", "1", "--seed", str(2**64)], "--seed"),
        (
            ["play", "Hopper-v5", "--optimizer", "pycma", "--population-size", "2"],
            "pycma needs a population of at least 3, got 2",
        ),
        (["report", "/no/such/experiment"], "/no/such/experiment does not exist"),
        (["train", "Hopper-v5", "--budget", "1.5e3x"], "--budget"),
        # env kwargs that gymnasium.make takes but reset chokes on ('nan' is text, not a float)
        (
            ["play", "Hopper-v5", "--env-kwargs", "reset_noise_scale:nan", "--max-steps", "1"],
            "cannot reset Hopper-v5 with reset_noise_scale='nan' (TypeError",
        ),
        # MuJoCo steps no physics for nstep < 1: every step would return the start state
        (
            ["play", "Hopper-v5", "--env-kwargs", "frame_skip:-1", "--max-steps", "1"],
            "Hopper-v5's frame_skip is -1; it must be a whole number >= 1",
        ),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(args, needle):
    result = run_cli(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert needle in lines[0]
    assert "Traceback" not in result.stderr
    assert result.stdout == ""


def test_a_checkpoint_with_non_finite_weights_is_refused_in_one_line(tmp_path):
    from prhea import checkpoint

    header, arrays = checkpoint.load(checkpoint.pretrained_path("Hopper-v5"))
    arrays["params/value/w1"] = arrays["params/value/w1"].copy()
    arrays["params/value/w1"][0, 0] = np.nan
    header.pop("arrays", None)
    checkpoint.save(tmp_path / "nan.npz", header, arrays)
    result = run_cli(
        "play", "Hopper-v5", "--algo", "prhea", "--checkpoint", str(tmp_path / "nan.npz"),
        "--max-steps", "1",
    )  # fmt: skip
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "params/value/w1 holds NaN or infinite weights" in result.stderr


def test_bench_of_a_corrupt_training_run_names_the_run(tmp_path):
    run = tmp_path / "run"
    trained = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "2000", "--out", str(run), "--no-progress"
    )
    assert trained.returncode == 0, trained.stderr
    # 2000 simulator steps execute a few dozen actions: the networks never learned
    assert "note: learning never started: it waits for 5000 samples" in trained.stderr
    assert "raise --budget or lower --replay-start" in trained.stderr
    # a resumed run keeps its --replay-start, so the advice is only the budget's
    resumed = run_cli("train", "--resume", str(run), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert f"train on with --resume {run} --budget N" in resumed.stderr, resumed.stderr
    assert "lower --replay-start" not in resumed.stderr
    data = (run / "checkpoint.npz").read_bytes()
    (run / "checkpoint.npz").write_bytes(data[: len(data) // 2])
    result = run_cli("bench", "InvertedPendulum-v5", "--training", str(run), "--cycles", "2")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    # the last line, after the progress bar that it closes
    last = result.stderr.strip().splitlines()[-1]
    assert f"{run / 'checkpoint.npz'} is truncated or corrupt" in last


def test_a_pickled_npz_is_named_as_such_and_never_loaded(tmp_path):
    from prhea import checkpoint

    np.savez(tmp_path / "pickled.npz", header=np.array([{"format": "x"}], dtype=object))
    with pytest.raises(checkpoint.CheckpointError, match="holds pickled objects, which prhea"):
        checkpoint.load(tmp_path / "pickled.npz")


def test_video_into_a_directory_is_refused_before_playing(tmp_path):
    (tmp_path / "x.mp4").mkdir()
    result = run_cli("play", "Hopper-v5", "--max-steps", "1", "--video", str(tmp_path / "x.mp4"))
    assert result.returncode == 2 and "is a directory" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_the_largest_seed_plays(tmp_path):
    out = tmp_path / "trajectories"
    result = run_cli(
        "play", "InvertedPendulum-v5", "--max-steps", "2", "--horizon", "2", "--generations",
        "1", "--seed", str(2**63 - 1), "--json", "--save-trajectories", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    with np.load(next(out.glob("*.npz"))) as saved:
        assert int(saved["seed"]) == 2**63 - 1


def test_unknown_env_error_lists_what_is_supported():
    with pytest.raises(UnsupportedEnvError, match="Hopper-v5.*MujocoEnv"):
        make_env("Nope-v0")


def test_nan_actions_are_rejected_by_the_forward_model():
    env = make_env("Hopper-v5")
    env.reset(seed=0)
    model = make_forward_model(env, threads=1)
    actions = np.zeros((2, 5, 3))
    actions[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        model.simulate(model.capture(env.unwrapped.data), actions)


def test_wrong_action_shape_is_rejected():
    env = make_env("Hopper-v5")
    env.reset(seed=0)
    model = make_forward_model(env, threads=1)
    with pytest.raises(ValueError, match="shape"):
        model.simulate(model.capture(env.unwrapped.data), np.zeros((2, 5, 4)))


def test_non_mujoco_env_is_rejected_by_the_forward_model():
    import gymnasium as gym

    with pytest.raises(UnsupportedEnvError, match="no MuJoCo state"):
        make_forward_model(gym.make("CartPole-v1"))


SWING = """<mujoco><worldbody><body><joint name="j" type="hinge" axis="0 1 0"/>
<geom type="capsule" fromto="0 0 0 0 0 1" size="0.05"/></body></worldbody>
<actuator><motor joint="j" ctrlrange="-1 1"/></actuator></mujoco>"""


def run_users_task(folder, *args):
    """The CLI run in `folder`, where a module of the user's registers their task."""
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=folder,
        env={**os.environ, "PYTHONPATH": str(folder)},
    )


def test_a_users_env_without_get_obs_is_one_line_before_any_planning(tmp_path):
    # a MujocoEnv of one's own that builds its observation inline, in step() and reset_model()
    xml = tmp_path / "swing.xml"
    xml.write_text(SWING)
    module = tmp_path / "swing_task.py"
    module.write_text(
        "import numpy as np, gymnasium as gym\n"
        "from gymnasium.envs.mujoco.mujoco_env import MujocoEnv\n"
        "class Swing(MujocoEnv):\n"
        "    metadata = {'render_modes': ['rgb_array'], 'render_fps': 250}\n"
        "    def __init__(self, **kw):\n"
        f"        super().__init__({str(xml)!r}, 2, observation_space=gym.spaces.Box(\n"
        "            -np.inf, np.inf, (2,)), **kw)\n"
        "    def step(self, a):\n"
        "        self.do_simulation(a, self.frame_skip)\n"
        "        obs = np.concatenate([self.data.qpos, self.data.qvel])\n"
        "        return obs, float(np.cos(self.data.qpos[0])), False, False, {}\n"
        "    def reset_model(self):\n"
        "        return np.concatenate([self.data.qpos, self.data.qvel])\n"
        "gym.register('Swing-v0', entry_point=Swing, max_episode_steps=50)\n"
    )
    result = run_users_task(tmp_path, "play", "swing_task:Swing-v0", "--max-steps", "3")
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("prhea: error: ") and "Traceback" not in result.stderr
    assert "no _get_obs() method" in result.stderr


def test_native_learner_without_the_kernel_is_one_line(monkeypatch, capsys, tmp_path):
    from prhea import cli

    monkeypatch.setenv("PRHEA_NO_NATIVE", "1")
    run_dir = tmp_path / "run"
    args = ["train", "Hopper-v5", "--learner", "native", "--no-progress", "--out", str(run_dir)]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--learner jax" in err[0] and "PRHEA_NO_NATIVE" in err[0]
    assert not run_dir.exists()  # refused before the run directory is made


def test_a_prior_made_with_env_kwargs_names_them_when_the_env_does_not_fit(tmp_path):
    from prhea import checkpoint
    from prhea.mlp import param_shapes

    # Hopper-v5 observes its x position too with this argument: 12 values, not 11
    kwargs = {"exclude_current_positions_from_observation": False}
    params = {k: np.zeros(shape, np.float32) for k, shape in param_shapes(12, 3).items()}
    path = tmp_path / "prior.npz"
    checkpoint.save_weights(path, "Hopper-v5", 12, 3, params, "test", env_kwargs=kwargs)
    play = ["play", "Hopper-v5", "--algo", "prhea", "--checkpoint", str(path), "--max-steps", "1"]
    # another env than the prior's: refused, naming the prior's
    result = run_cli(*play, "--env-kwargs", "frame_skip:4")
    assert result.returncode == 2, result.stderr
    assert "--env-kwargs exclude_current_positions_from_observation:False" in result.stderr
    fitted = run_cli(*play, "--env-kwargs", "exclude_current_positions_from_observation:False")
    assert fitted.returncode == 0, fitted.stderr
    # none given: the prior's own
    own = run_cli(*play)
    assert own.returncode == 0, own.stderr
    assert "playing in the env the networks were trained in" in own.stderr


def test_an_experiment_and_a_training_run_never_share_a_directory(tmp_path):
    run = tmp_path / "run"
    trained = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "200", "--out", str(run), "--no-progress"
    )
    assert trained.returncode == 0, trained.stderr
    before = sorted(p.name for p in run.iterdir())
    for out, needle in [
        (run, f"--out {run} is a training run"),
        (run / "sub", f"--out {run / 'sub'} lies inside {run}, which is a training run"),
    ]:
        for extra in ([], ["--status"]):
            result = run_cli("experiment", "examples/tiny.toml", "--out", str(out), *extra)
            assert result.returncode == 2 and "Traceback" not in result.stderr
            assert result.stderr.strip().splitlines() == [
                f"prhea: error: {needle}; give the experiment a directory of its own"
            ]
    assert sorted(p.name for p in run.iterdir()) == before and not (run / "sub").exists()
    # nor does a training run go into an experiment directory
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "grid.json").write_text("{}")
    exp = str(tmp_path / "exp")
    result = run_cli("train", "InvertedPendulum-v5", "--budget", "200", "--out", exp)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"{tmp_path / 'exp'} is an experiment directory" in result.stderr
    assert sorted(p.name for p in (tmp_path / "exp").iterdir()) == ["grid.json"]


@pytest.mark.parametrize("table", ["planner", "train"])
def test_a_grid_whose_elites_fill_a_tasks_population_is_refused_before_any_job(tmp_path, table):
    # H = 5: Hopper's NP is 12 (D = 15), InvertedPendulum's 8 (D = 5); 10 elites fit only
    # Hopper's. In `train`, only p-RHEA's training planner has them.
    grid = tmp_path / "g.toml"
    algos = "algo = 'prhea'\nbudget = 1000\n" + (
        "planner = { optimizer = 'icem', elites = 10 }\n"
        if table == "planner"
        else "train = { optimizer = 'icem', elites = 10, horizon = 5 }\n"
    )
    grid.write_text(
        "name = 'g'\ntasks = ['Hopper-v5', 'InvertedPendulum-v5']\nseeds = [0]\nepisodes = 1\n"
        f"[[algos]]\nname = 'p'\nhorizon = 5\ngenerations = 2\n{algos}"
    )
    for extra in ([], ["--status"]):
        result = run_cli("experiment", str(grid), "--out", str(tmp_path / "exp"), *extra)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines() == [
            "prhea: error: InvertedPendulum-v5/p/seed0: elites (10) must be below the "
            "population size (8 here): with as many elites as samples, icem selects nothing; "
            "raise the population size or lower the elites"
        ]
    assert not (tmp_path / "exp").exists()
    hopper = run_cli(
        "experiment", str(grid), "--out", str(tmp_path / "exp"), "--status", "--only", "Hopper*"
    )
    assert hopper.returncode == 0, hopper.stderr


def test_a_grid_whose_planner_would_not_fit_in_memory_is_refused_before_any_job(tmp_path):
    # the grid's H = 2000 planner (about 60 MiB of rollout buffers on Hopper) against
    # 32 MiB of free memory: refused when the grid loads, not hours later when the job runs
    grid = tmp_path / "g.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\n"
        "[[algos]]\nname = 'big'\nalgo = 'rhea'\nhorizon = 2000\ngenerations = 1\n"
        "[[algos]]\nname = 'small'\nalgo = 'rhea'\nhorizon = 5\ngenerations = 1\n"
    )
    env = {**os.environ, "PRHEA_MEMORY_LIMIT": str(32 * 2**20)}
    command = [sys.executable, "-m", "prhea.cli", "experiment", str(grid), "--status"]
    command += ["--out", str(tmp_path / "exp")]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("prhea: error: Hopper-v5/big/seed0: H=2000, NP=") and "GiB" in line
    small = subprocess.run([*command, "--only", "*/small/*"], capture_output=True, env=env)
    assert small.returncode == 0, small.stderr


@pytest.mark.parametrize("delay", [0.3, 1.0, 1.6, 2.4, 4.0])
def test_ctrl_c_stops_a_command_whenever_it_comes(delay):
    # While the command loads (MuJoCo, JAX), and once it plays: a Ctrl-C that came during an
    # import or inside JAX's garbage-collector callback used to be lost, and the episode
    # played to its end with exit 0
    process = subprocess.Popen(
        [sys.executable, "-m", "prhea", "play", "Hopper-v5", "--threads", "1", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1].startswith("prhea: interrupted")


INTERRUPTED_SETUP = """
import os, signal, sys
from prhea import cli
from prhea.train import Trainer
create = Trainer.create.__func__
def interrupted(cls, *args, **kwargs):  # Ctrl-C while the run is set up (JAX compiles)
    os.kill(os.getpid(), signal.SIGINT)
    return create(cls, *args, **kwargs)
Trainer.create = classmethod(interrupted)
sys.exit(cli.main(sys.argv[1:]))
"""


def test_ctrl_c_while_a_run_is_set_up_stops_before_its_first_cycle(tmp_path):
    # a KeyboardInterrupt inside JAX's first compilation crashed the exit (a segfault)
    out = tmp_path / "run"
    train = ["train", "InvertedPendulum-v5", "--budget", "300", "--out", str(out), "--no-progress"]
    result = subprocess.run(
        [sys.executable, "-c", INTERRUPTED_SETUP, *train], capture_output=True, text=True
    )
    assert result.returncode == 130, result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        f"prhea: interrupted while setting up the run; {out} has no checkpoint yet: the same "
        "command starts it afresh"
    )
    assert not (out / "checkpoint.npz").exists()
    again = subprocess.run([sys.executable, "-m", "prhea", *train], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert (out / "checkpoint.npz").exists()


@pytest.mark.parametrize(
    ("observation_space", "action_space", "needle"),
    [
        (
            "gym.spaces.Dict({'x': gym.spaces.Box(-np.inf, np.inf, (2,))})",
            None,
            "has a Dict observation",
        ),
        ("gym.spaces.Box(-1, 1, (2,))", "gym.spaces.Discrete(3)", "has a Discrete action"),
    ],
)
def test_a_users_env_whose_spaces_prhea_cannot_plan_is_one_line(
    tmp_path, observation_space, action_space, needle
):
    # goal-conditioned envs observe dicts; some envs act discretely
    xml = tmp_path / "swing.xml"
    xml.write_text(SWING)
    (tmp_path / "odd_task.py").write_text(
        "import numpy as np, gymnasium as gym\n"
        "from gymnasium.envs.mujoco.mujoco_env import MujocoEnv\n"
        "class Odd(MujocoEnv):\n"
        "    metadata = {'render_modes': ['rgb_array'], 'render_fps': 250}\n"
        "    def __init__(self, **kw):\n"
        f"        super().__init__({str(xml)!r}, 2, observation_space={observation_space}, **kw)\n"
        + (f"        self.action_space = {action_space}\n" if action_space else "")
        + "    def _get_obs(self):\n"
        "        return np.concatenate([self.data.qpos, self.data.qvel])\n"
        "gym.register('Odd-v0', entry_point=Odd, max_episode_steps=50)\n"
    )
    for command in (["play", "odd_task:Odd-v0", "--max-steps", "3"], ["train", "odd_task:Odd-v0"]):
        result = run_users_task(tmp_path, *command)
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines() == [
            f"prhea: error: 'odd_task:Odd-v0' {needle} space; prhea plans continuous actions "
            "and learns from flat observations (Box spaces)"
        ]


def test_a_users_env_with_python_state_is_one_line(tmp_path):
    # reset_model sets an attribute that step() reads: prhea's copies carry MjData only
    xml = tmp_path / "swing.xml"
    xml.write_text(SWING)
    (tmp_path / "counted.py").write_text(
        "import numpy as np, gymnasium as gym\n"
        "from gymnasium.envs.mujoco.mujoco_env import MujocoEnv\n"
        "class Counted(MujocoEnv):\n"
        "    metadata = {'render_modes': ['rgb_array'], 'render_fps': 250}\n"
        "    def __init__(self, **kw):\n"
        f"        super().__init__({str(xml)!r}, 2, observation_space=gym.spaces.Box(\n"
        "            -np.inf, np.inf, (2,)), **kw)\n"
        "    def _get_obs(self):\n"
        "        return np.concatenate([self.data.qpos, self.data.qvel])\n"
        "    def step(self, a):\n"
        "        self.do_simulation(a, self.frame_skip)\n"
        "        self.steps += 1\n"
        "        return self._get_obs(), 1.0, False, False, {}\n"
        "    def reset_model(self):\n"
        "        self.steps = 0\n"
        "        return self._get_obs()\n"
        "gym.register('Counted-v0', entry_point=Counted, max_episode_steps=50)\n"
    )
    result = run_users_task(tmp_path, "play", "counted:Counted-v0", "--max-steps", "3")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        "prhea: error: Counted-v0: its step() failed on prhea's copy of the env "
        "(AttributeError: 'Counted' object has no attribute 'steps'); a copy carries the "
        "MjData state only, not Python attributes that reset() or step() keep (a step "
        "counter, say)"
    )


def test_a_grid_is_refused_in_another_grids_experiment_directory(tmp_path):
    # its report would show only the new grid's jobs, hiding the other grid's results
    out = tmp_path / "exp"
    out.mkdir()
    (out / "grid.json").write_text(json.dumps({"name": "first"}))
    grid = tmp_path / "second.toml"
    grid.write_text(
        "name = 'second'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n"
    )
    command = [sys.executable, "-m", "prhea.cli", "experiment", str(grid), "--out", str(out)]
    refused = subprocess.run([*command, "--no-progress"], capture_output=True, text=True)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert f"{out} holds the experiment 'first', and this grid is 'second'" in line
    assert not (out / "Hopper-v5").exists()
    status = subprocess.run([*command, "--status"], capture_output=True, text=True)
    assert status.returncode == 0, status.stderr
    forced = subprocess.run([*command, "--force", "--no-progress"], capture_output=True, text=True)
    assert forced.returncode == 0, forced.stderr
    assert json.loads((out / "grid.json").read_text())["name"] == "second"


def test_a_mujoco_gl_that_mujoco_does_not_know_is_one_line():
    # MuJoCo refuses it when it is imported, which every command does (--help too)
    env = {**os.environ, "MUJOCO_GL": "bogus"}
    for args in (["--help"], ["play", "Hopper-v5"]):
        result = subprocess.run(
            [sys.executable, "-m", "prhea", *args], capture_output=True, text=True, env=env
        )
        assert result.returncode == 2
        assert result.stderr.strip().splitlines() == [
            "prhea: error: MuJoCo does not know MUJOCO_GL='bogus'; use egl (headless, the "
            "default), osmesa or glfw, or unset it"
        ]


def test_a_bare_prhea_shows_its_commands_and_version_says_which():
    bare = subprocess.run([sys.executable, "-m", "prhea"], capture_output=True, text=True)
    assert bare.returncode == 2 and bare.stderr.startswith("usage: prhea ")
    for command in ("play", "train", "experiment", "report", "bench"):
        assert f"    {command} " in bare.stderr
    from importlib.metadata import version

    shown = run_cli("--version")
    assert shown.returncode == 0 and shown.stdout.strip() == f"prhea {version('prhea')}"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_more_threads_than_cores_is_noted_and_plays_the_same():
    # a batch system's allocation (or taskset) of one core, and --threads 2
    core = min(os.sched_getaffinity(0))
    args = ["play", "Hopper-v5", "--max-steps", "2", "--generations", "1", "--json"]
    results = []
    for threads, cores in (("2", {core}), ("1", {core})):
        result = subprocess.run(
            [sys.executable, "-m", "prhea.cli", *args, "--threads", threads],
            capture_output=True,
            text=True,
            timeout=120,
            preexec_fn=lambda cores=cores: os.sched_setaffinity(0, cores),
        )
        assert result.returncode == 0, result.stderr
        noted = "note: --threads 2 is more than the 1 core this process may run on"
        assert (noted in result.stderr) == (threads == "2"), result.stderr
        results.append(json.loads(result.stdout)["episodes"][0]["return"])
    assert results[0] == results[1]
