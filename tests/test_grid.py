"""Grid files are parsed strictly; edited grids, second writers and stray files are refused."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from prhea import experiment
from prhea.experiment import (
    ExperimentError,
    _write_tree,
    changed_jobs,
    jobs_of,
    load_grid,
    run_experiment,
)
from prhea.grid import grid_from_json
from prhea.locks import DirectoryLock, LockedError

HEAD = "tasks = ['Hopper-v5']\nseeds = [0]\n"
RHEA = "[[algos]]\nname = 'r'\nalgo = 'rhea'\n"
WALL_COLUMNS = ("wall_s", "sim_steps_per_s", "learn_s")


def run_cli(*args, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
        **kwargs,
    )


def write(tmp_path, text, name="grid.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


PRHEA = "[[algos]]\nname = 'p'\nalgo = 'prhea'\n"


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (HEAD + RHEA + "horizn = 5\n", "unknown key 'horizn'"),
        (HEAD + "epsiodes = 3\n" + RHEA, "unknown key 'epsiodes'"),
        ("tasks = 'Hopper-v5'\nseeds = [0]\n" + RHEA, "tasks must be a non-empty list"),
        (HEAD + RHEA + "horizon = 2.9\n", "horizon must be an integer, got 2.9"),
        (HEAD + RHEA + "horizon = true\n", "horizon must be an integer"),
        (HEAD + "[[algos]]\nname = '../../../escape'\nalgo = 'rhea'\n", "not a safe directory"),
        ("tasks = ['../Hopper-v5']\nseeds = [0]\n" + RHEA, "not a safe directory"),
        ("tasks = ['Hopper-v5']\nseeds = [-1]\n" + RHEA, "seeds must be in [0, 2147483647]"),
        ("tasks = ['Hopper-v5']\nseeds = [4294967296]\n" + RHEA, "seeds must be in"),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\nbudget = 0\n", "budget must be >= 1"),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\nbudget = -5\n", "budget must be >= 1"),
        (HEAD + "max_steps = 0\n" + RHEA, "max_steps must be >= 1"),
        (HEAD + "episodes = 0\n" + RHEA, "episodes must be >= 1"),
        (HEAD + RHEA + "budget = 100\n", "rhea does not train: budget is for prhea and ppo"),
        (HEAD + RHEA + "train = { gamma = 0.9 }\n", "rhea does not train: train is for prhea"),
        (
            HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\ntrain = { seed = 3 }\n",
            "train.seed is the job's own; set seeds on the algorithm",
        ),
        (HEAD + RHEA + "episodes = { 'Walker2d-v5' = 2 }\n", "not one of its tasks"),
        (HEAD + RHEA + "tasks = ['Ant-v5']\n", "are not the grid's tasks"),
        (HEAD + RHEA + "planner = { gama = 0.9 }\n", "unknown setting 'gama'"),
        (HEAD + RHEA + "planner = { gamma = 'x' }\n", "planner.gamma must be a number, got 'x'"),
        (HEAD + RHEA + "planner = { gamma = 2.0 }\n", "gamma must be in (0, 1]"),
        (HEAD + RHEA + "planner = { horizon = 5 }\n", "set horizon on the algorithm"),
        # the command line's ranges hold in grids too (NaN, inf and signs included)
        (HEAD + RHEA + "planner = { reward_scale = nan }\n", "reward_scale must be a finite"),
        (HEAD + RHEA + "planner = { reward_scale = -1.0 }\n", "reward_scale must be a finite"),
        (HEAD + RHEA + "planner = { sigma_scale = inf }\n", "sigma_scale must be a finite"),
        (HEAD + RHEA + "planner = { value_weight = 0.0 }\n", "value_weight is for prhea"),
        (
            HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\nplanner = { value_weight = -1.0 }\n",
            "value_weight must be a finite number >= 0",
        ),
        (HEAD + PRHEA + "train = { learning_rate = nan }\n", "learning_rate must be a finite"),
        (HEAD + PRHEA + "train = { learning_rate = -1.0 }\n", "learning_rate must be a finite"),
        (HEAD + PRHEA + "train = { rms_eps = 0.0 }\n", "rms_eps must be a finite number > 0"),
        (HEAD + PRHEA + "train = { rms_decay = 2.0 }\n", "rms_decay must be in (0, 1]"),
        (HEAD + PRHEA + "train = { rms_decay = nan }\n", "rms_decay must be in (0, 1]"),
        (HEAD + PRHEA + "train = { max_grad_norm = inf }\n", "max_grad_norm must be a finite"),
        (HEAD + PRHEA + "train = { reward_scale = nan }\n", "reward_scale must be a finite"),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\ntrain = { seed = 3 }\n", "job's own"),
        (HEAD + PRHEA + "train = { env_kwargs = { frame_skip = 2 } }\n", "is the grid's"),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\ntrain = { batch = 3 }\n", "unknown"),
        (
            HEAD
            + "[[algos]]\nname = 'p'\nalgo = 'prhea'\ntrain = { checkpoint_every_cycles = 0 }\n",
            "checkpoint_every_cycles must be >= 1",
        ),
        (
            HEAD
            + "[[algos]]\nname = 'p'\nalgo = 'prhea'\ntrain = { checkpoint_every_minutes = 0 }\n",
            "checkpoint_every_minutes must be > 0",
        ),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'ppo'\nhorizon = 5\n", "a ppo algorithm has none"),
        (
            HEAD + "[[algos]]\nname = 'p'\nalgo = 'ppo'\ntrain = { batch_size = 8 }\n",
            "train is a p-RHEA training setting; a ppo algorithm has none",
        ),
        (HEAD + RHEA + RHEA, "algo name listed twice: r"),
        (HEAD + RHEA + "priority = 1.5\n", "priority must be an integer"),
        (HEAD + RHEA + "priority = { 'Ant-v5' = 1 }\n", "not one of its tasks"),
        (HEAD + RHEA + "episode_seed = -1\n", "episode_seed must be in [0, 2147483647]"),
        (HEAD + RHEA + "episode_seed = '100'\n", "episode_seed must be an integer"),
        (
            HEAD + "env_kwargs = { 'Hopper-v5' = { render_mode = 'human' } }\n" + RHEA,
            "render_mode is not an env keyword prhea passes on",
        ),
    ],
)
def test_bad_grids_are_refused(tmp_path, content, needle):
    with pytest.raises(ExperimentError) as info:
        load_grid(write(tmp_path, content))
    assert needle in str(info.value)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (HEAD + RHEA + "horizn = 5\n", "unknown key 'horizn'"),
        (HEAD + "[[algos]]\nname = '../../../escape'\nalgo = 'rhea'\n", "not a safe directory"),
        (HEAD + "[[algos]]\nname = 'p'\nalgo = 'prhea'\nbudget = 0\n", "budget must be >= 1"),
    ],
)
def test_the_cli_refuses_a_bad_grid_in_one_line_before_any_work(tmp_path, content, needle):
    path = write(tmp_path, content)
    result = run_cli("experiment", str(path), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert needle in result.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path.parent / "escape").exists()


def test_per_task_seeds_episodes_and_budgets_resolve_into_jobs(tmp_path):
    path = write(
        tmp_path,
        "tasks = ['Hopper-v5', 'Ant-v5']\nseeds = [0, 1]\nepisodes = 4\n"
        "[[algos]]\nname = 'p'\nalgo = 'prhea'\nseeds = { 'Ant-v5' = [7] }\n"
        "episodes = { '*' = 2, 'Ant-v5' = 1 }\nbudget = { 'Hopper-v5' = 1000 }\n"
        "[[algos]]\nname = 'ppo'\nalgo = 'ppo'\ntasks = ['Hopper-v5']\n",
    )
    jobs = {job.key: job for job in jobs_of(load_grid(path))}
    assert sorted(jobs) == [
        "Ant-v5/p/seed7",
        "Hopper-v5/p/seed0",
        "Hopper-v5/p/seed1",
        "Hopper-v5/ppo/seed0",
        "Hopper-v5/ppo/seed1",
    ]
    assert jobs["Ant-v5/p/seed7"].episodes == 1 and jobs["Hopper-v5/p/seed0"].episodes == 2
    assert jobs["Hopper-v5/ppo/seed0"].episodes == 4  # the grid's
    assert jobs["Hopper-v5/p/seed1"].budget == 1000
    assert jobs["Ant-v5/p/seed7"].budget == 50_000_000  # the paper's
    assert jobs["Hopper-v5/ppo/seed0"].budget == 1_000_000  # the paper's PPO2 column


def test_jobs_start_by_priority_per_task_then_most_work_left(tmp_path):
    path = write(
        tmp_path,
        "tasks = ['Hopper-v5', 'HalfCheetah-v5']\nseeds = [0, 1]\n"
        "[[algos]]\nname = 'p'\nalgo = 'prhea'\npriority = { 'Hopper-v5' = 1 }\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\npriority = -1\n",
    )
    jobs = jobs_of(load_grid(path))
    left = {j.key: 100.0 if j.task == "HalfCheetah-v5" else 1.0 for j in jobs}
    left["Hopper-v5/p/seed1"] = 2.0
    order = [j.key for j in experiment.start_order(jobs, left)]
    assert order == [
        "Hopper-v5/p/seed1",  # priority 1, more work left than seed 0
        "Hopper-v5/p/seed0",
        "HalfCheetah-v5/p/seed0",  # priority 0 (the default): the largest first
        "HalfCheetah-v5/p/seed1",
        "HalfCheetah-v5/r/seed0",  # priority -1 last
        "HalfCheetah-v5/r/seed1",
        "Hopper-v5/r/seed0",
        "Hopper-v5/r/seed1",
    ]
    # a grid.json written before per-task priorities (one integer) still loads
    data = json.loads(json.dumps(dataclasses.asdict(load_grid(path))))
    data["algos"][1]["priority"] = -1
    assert [j.priority for j in jobs_of(grid_from_json(data))] == [1, 1, -1, -1, 0, 0, -1, -1]


def test_an_edited_grid_is_refused_and_force_reruns_the_changed_jobs(tmp_path):
    # one grid, edited (a copy under another file name keeps its name)
    grid = "name = 'g'\n" + HEAD
    grid += "episodes = 1\nmax_steps = 3\n[[algos]]\nname = 'r'\nalgo = 'rhea'\n"
    first = write(tmp_path, grid + "horizon = 3\ngenerations = 1\n", "a.toml")
    out = tmp_path / "exp"
    run_experiment(load_grid(first), out, workers=1)
    results = out / "Hopper-v5/r/seed0/results.json"
    before = json.loads(results.read_text())
    edited = write(tmp_path, grid + "horizon = 4\ngenerations = 1\n", "b.toml")
    assert changed_jobs(jobs_of(load_grid(edited)), out) == {
        "Hopper-v5/r/seed0": ["horizon 3 -> 4"]
    }
    result = run_cli("experiment", str(edited), "--out", str(out), "--no-progress")
    assert result.returncode == 2
    assert "Hopper-v5/r/seed0: horizon 3 -> 4" in result.stderr and "--force" in result.stderr
    assert json.loads(results.read_text()) == before  # the old results stay as they were
    assert json.loads((out / "grid.json").read_text())["algos"][0]["horizon"] == 3
    forced = run_cli("experiment", str(edited), "--out", str(out), "--no-progress", "--force")
    assert forced.returncode == 0, forced.stderr
    assert json.loads(results.read_text())["horizon"] == 4


def test_env_kwargs_added_to_a_grid_change_its_jobs(tmp_path):
    grid = HEAD + "episodes = 1\nmax_steps = 2\n"
    algo = "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n"
    out = tmp_path / "exp"
    run_experiment(load_grid(write(tmp_path, grid + algo, "a.toml")), out, workers=1)
    kwargs = "env_kwargs = { 'Hopper-v5' = { frame_skip = 5 } }\n"
    edited = load_grid(write(tmp_path, grid + kwargs + algo, "b.toml"))
    assert changed_jobs(jobs_of(edited), out) == {
        "Hopper-v5/r/seed0": ['env_kwargs {} -> {"frame_skip": 5}']
    }


def test_episode_seed_sets_the_env_seeds_and_may_change_until_an_episode_is_played(tmp_path):
    grid = "tasks = ['Hopper-v5']\nseeds = [0, 1]\n"
    algo = "episodes = 2\nmax_steps = 2\n[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\n"
    default = jobs_of(load_grid(write(tmp_path, grid + algo, "a.toml")))
    assert [[j.env_seed(i) for i in range(2)] for j in default] == [[10000, 10001], [20000, 20001]]
    seeded = load_grid(write(tmp_path, grid + algo + "episode_seed = 100\n", "b.toml"))
    assert [[j.env_seed(i) for i in range(2)] for j in jobs_of(seeded)] == [[100, 101]] * 2
    run_experiment(seeded, tmp_path / "played", workers=1)
    played = json.loads((tmp_path / "played/Hopper-v5/r/seed1/results.json").read_text())
    assert [e["seed"] for e in played["episodes"]] == [100, 101]
    out = tmp_path / "exp"
    # a job that has not played yet (its training, say, is under way) takes the new seeds
    folder = out / "Hopper-v5/r/seed0"
    folder.mkdir(parents=True)
    (folder / "job.json").write_text(json.dumps(default[0].settings()))
    assert changed_jobs(jobs_of(seeded), out) == {}
    # one that has played an episode keeps the seeds it played with
    (folder / "episodes").mkdir()
    (folder / "episodes" / "episode0.json").write_text("{}")
    assert changed_jobs(jobs_of(seeded), out) == {
        "Hopper-v5/r/seed0": ["episode_seed 10000 -> 100"]
    }
    # the default, given as a number, is no change
    explicit = load_grid(write(tmp_path, grid + algo + "episode_seed = 10000\n", "c.toml"))
    assert changed_jobs(jobs_of(explicit)[:1], out) == {}
    # and a grid that leaves it out matches a job.json written before the key existed
    old = {k: v for k, v in default[0].settings().items() if k != "episode_seed"}
    (folder / "job.json").write_text(json.dumps(old))
    assert changed_jobs(default, out) == {}


def test_fewer_episodes_keep_the_first_ones_and_more_come_back(tmp_path):
    # an RHEA H=50 episode takes hours: asking for fewer must not replay those kept
    grid = "tasks = ['Hopper-v5']\nseeds = [0]\nmax_steps = 3\n"
    algo = "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n"
    out = tmp_path / "exp"
    three = run_experiment(load_grid(write(tmp_path, grid + "episodes = 3\n" + algo)), out, 1)
    summaries = sorted((out / "Hopper-v5/r/seed0/episodes").glob("episode*.json"))
    written = [p.stat().st_mtime_ns for p in summaries]
    (one,) = run_experiment(load_grid(write(tmp_path, grid + "episodes = 1\n" + algo)), out, 1)
    assert one["episodes"] == three[0]["episodes"][:1]
    assert one["mean"] == three[0]["episodes"][0]["return"]
    (again,) = run_experiment(load_grid(write(tmp_path, grid + "episodes = 3\n" + algo)), out, 1)
    assert again["episodes"] == three[0]["episodes"]
    assert [p.stat().st_mtime_ns for p in summaries] == written  # none was played again


def test_force_on_an_evaluation_change_keeps_the_training(tmp_path):
    grid = "tasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\n"
    algo = "[[algos]]\nname = 'p'\nalgo = 'prhea'\n"
    (before,) = jobs_of(load_grid(write(tmp_path, grid + algo, "a.toml")))
    out = tmp_path / "exp"
    folder = out / before.key
    (folder / "train").mkdir(parents=True)
    (folder / "train" / "checkpoint.npz").write_bytes(b"a training of hours")
    (folder / "episodes").mkdir()
    (folder / "episodes" / "episode0.json").write_text("{}")
    (folder / "results.json").write_text(json.dumps({"episodes": [{}]}))
    (folder / "job.json").write_text(json.dumps(before.settings()))
    replay = load_grid(write(tmp_path, grid + algo + "episode_seed = 100\nhorizon = 50\n"))
    with pytest.raises(ExperimentError, match="episode_seed 10000 -> 100, horizon 20 -> 50"):
        experiment._open_jobs(jobs_of(replay), out, force=False)
    experiment._open_jobs(jobs_of(replay), out, force=True)
    assert (folder / "train" / "checkpoint.npz").read_bytes() == b"a training of hours"
    assert not (folder / "episodes").exists() and not (folder / "results.json").exists()
    assert json.loads((folder / "job.json").read_text())["episode_seed"] == 100
    # a change to what it trains with deletes the training too
    retrain = load_grid(write(tmp_path, grid + algo + "train = { value_target_tau = 0.02 }\n"))
    experiment._open_jobs(jobs_of(retrain), out, force=True)
    assert not folder.exists()


def test_only_runs_the_jobs_its_patterns_match(tmp_path):
    grid = load_grid(
        write(
            tmp_path,
            "tasks = ['Hopper-v5', 'InvertedPendulum-v5']\nseeds = [0, 1]\nepisodes = 1\n"
            "max_steps = 2\n[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\n",
        )
    )
    out = tmp_path / "exp"
    results = run_experiment(grid, out, workers=1, only=("Hopper-v5/*", "*/seed1"))
    keys = sorted(f"{r['task']}/{r['algo']}/seed{r['seed']}" for r in results)
    assert keys == ["Hopper-v5/r/seed0", "Hopper-v5/r/seed1", "InvertedPendulum-v5/r/seed1"]
    assert not (out / "InvertedPendulum-v5/r/seed0").exists()
    with pytest.raises(ExperimentError, match="--only 'Walker2d-v5/.' matches none"):
        run_experiment(grid, out, workers=1, only=("Walker2d-v5/*",))
    status = run_cli("experiment", str(tmp_path / "grid.toml"), "--out", str(out), "--status",
                     "--only", "InvertedPendulum-v5/*")  # fmt: skip
    assert status.returncode == 0, status.stderr
    lines = status.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines[:-1]] == [
        "InvertedPendulum-v5/r/seed0",
        "InvertedPendulum-v5/r/seed1",
    ]
    assert lines[-1].startswith("1 of 2 jobs finished")


def test_more_episodes_play_only_the_missing_ones(tmp_path):
    grid = HEAD + "max_steps = 3\n[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 3\n"
    out = tmp_path / "exp"
    run_experiment(load_grid(write(tmp_path, grid + "episodes = 1\n", "a.toml")), out)
    first = out / "Hopper-v5/r/seed0/episodes/episode0.json"
    stamp = first.stat().st_mtime_ns
    run_experiment(load_grid(write(tmp_path, grid + "episodes = 2\n", "b.toml")), out)
    results = json.loads((out / "Hopper-v5/r/seed0/results.json").read_text())
    assert len(results["episodes"]) == 2 and first.stat().st_mtime_ns == stamp
    assert json.loads((out / "Hopper-v5/r/seed0/job.json").read_text())["episodes"] == 2


def test_status_tells_what_a_rerun_of_an_edited_grid_would_do(tmp_path):
    from prhea.experiment import grid_status

    grid = HEAD + "max_steps = 3\n[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 3\n"
    out = tmp_path / "exp"
    run_experiment(load_grid(write(tmp_path, grid + "episodes = 1\n", "a.toml")), out)
    lines = grid_status(load_grid(write(tmp_path, grid + "episodes = 1\n", "a.toml")), out)
    assert lines[0].endswith("finished, episodes 1/1") and lines[-1] == "1 of 1 job finished"
    # more episodes: the job has one to play, so it is not finished
    lines = grid_status(load_grid(write(tmp_path, grid + "episodes = 2\n", "b.toml")), out)
    assert "started, episodes 1/2" in lines[0]
    assert lines[-1].startswith("0 of 1 job finished")
    # another horizon: a run would refuse the job, and the status says so
    edited = grid.replace("horizon = 3", "horizon = 4") + "episodes = 1\n"
    lines = grid_status(load_grid(write(tmp_path, edited, "c.toml")), out)
    assert lines[0].endswith(
        "ran with other settings (horizon 3 -> 4): a run refuses it without --force"
    )
    assert lines[-1].startswith("0 of 1 job finished")


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    lock = DirectoryLock(tmp_path / "run", "run directory")
    with pytest.raises(LockedError, match=f"in use by process {os.getpid()}"):
        DirectoryLock(tmp_path / "run", "run directory")
    lock.release()
    DirectoryLock(tmp_path / "run", "run directory").release()  # free again


def test_two_trainings_on_one_run_directory(tmp_path):
    out = tmp_path / "run"
    args = ["train", "InvertedPendulum-v5", "--budget", "400000", "--out", str(out)]
    first = subprocess.Popen(
        [sys.executable, "-m", "prhea.cli", *args, "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "progress.csv").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (out / "progress.csv").exists()
        config = (out / "config.json").read_bytes()
        second = run_cli(*args, "--no-progress", "--seed", "5")
        assert second.returncode == 2
        assert f"in use by process {first.pid}" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
        resumed = run_cli("train", "--resume", str(out), "--no-progress")
        assert resumed.returncode == 2 and f"in use by process {first.pid}" in resumed.stderr
        assert (out / "config.json").read_bytes() == config
    finally:
        first.terminate()
        first.communicate(timeout=120)
    assert first.returncode in (0, 130)  # finished, or stopped by the SIGTERM
    rows = (out / "progress.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[4]) for r in rows] == list(range(1, len(rows) + 1))


def test_two_experiments_on_one_directory(tmp_path):
    out = tmp_path / "exp"
    lock = DirectoryLock(out, "experiment directory")
    try:
        grid = write(tmp_path, HEAD + "max_steps = 2\nepisodes = 1\n" + RHEA + "horizon = 2\n")
        result = run_cli("experiment", str(grid), "--out", str(out), "--no-progress")
        assert result.returncode == 2
        assert f"experiment directory {out} is in use by process {os.getpid()}" in result.stderr
        assert not (out / "Hopper-v5").exists()
    finally:
        lock.release()


def test_files_returned_by_a_ray_task_stay_in_their_job_directory(tmp_path):
    job = tmp_path / "exp" / "Hopper-v5" / "r" / "seed0"
    for name in ("../../../../escape.txt", "/etc/passwd-copy", "episodes/../../seed1/x"):
        with pytest.raises(ExperimentError, match="outside"):
            _write_tree(job, {name: b"x"})
    assert not (tmp_path / "escape.txt").exists()
    order = []
    real = experiment.atomic_write_bytes
    experiment.atomic_write_bytes = lambda path, data: order.append(path.name) or real(path, data)
    try:
        _write_tree(job, {"results.json": b"{}", "episodes/episode0.json": b"{}", ".lock": b"1"})
    finally:
        experiment.atomic_write_bytes = real
    assert order == ["episode0.json", "results.json"]  # the results last, no lock file
    assert (job / "episodes" / "episode0.json").read_bytes() == b"{}"


def _stop_at(stop_step):
    def on_step(step, *_):
        if step == stop_step:
            raise KeyboardInterrupt

    return on_step


@pytest.mark.parametrize(
    ("optimizer", "knots"),
    [("cmaes", None), ("pycma", None), ("icem", None), ("mppi", None), ("ps", None), ("icem", 2)],
)
def test_an_interrupted_long_episode_goes_on_to_the_same_result(tmp_path, optimizer, knots):
    from prhea.config import PlannerConfig
    from prhea.evaluate import PlannerAgent

    # the optimisers that carry their search distribution from cycle to cycle (iCEM, MPPI,
    # predictive sampling) must get it back too
    config = PlannerConfig(horizon=4, generations=2, optimizer=optimizer, knots=knots)
    with PlannerAgent("Hopper-v5", config, threads=1) as agent:
        whole = agent.play(seed=3, max_steps=12, rng_seed=7)
        partial = tmp_path / "episode0.partial.npz"
        with pytest.raises(KeyboardInterrupt):  # saves after every step (every_s=0)
            agent.play_resumable(partial, 3, 12, rng_seed=7, on_step=_stop_at(6), every_s=0)
        with np.load(partial) as saved:
            assert len(saved["actions"]) == 5  # the steps before the interrupted one
        resumed = agent.play_resumable(partial, 3, 12, rng_seed=7, every_s=0)
    assert not partial.exists()
    np.testing.assert_array_equal(resumed.actions, whole.actions)
    np.testing.assert_array_equal(resumed.rewards, whole.rewards)
    assert resumed.sim_steps == whole.sim_steps


def test_a_partial_episode_that_does_not_replay_is_refused(tmp_path):
    from prhea.checkpoint import CheckpointError
    from prhea.config import PlannerConfig
    from prhea.evaluate import PlannerAgent, load_partial, save_partial
    from prhea.play import ReplayMismatchError

    partial = tmp_path / "episode0.partial.npz"
    with PlannerAgent("Hopper-v5", PlannerConfig(horizon=3, generations=1), threads=1) as agent:
        with pytest.raises(KeyboardInterrupt):
            agent.play_resumable(partial, 3, 6, every_s=0, on_step=_stop_at(4))
        rng = np.random.default_rng(0)
        saved = load_partial(partial, 3, rng, agent.setup())
        tampered = type(saved)(**{**saved.__dict__, "rewards": saved.rewards + 1e-12})
        save_partial(partial, tampered, rng, agent.setup())
        with pytest.raises(ReplayMismatchError, match="does not replay"):
            agent.play_resumable(partial, 3, 6)
    other = PlannerConfig(horizon=3, generations=2)  # another NG than the saved episode's
    with (
        PlannerAgent("Hopper-v5", other, threads=1) as agent,
        pytest.raises(CheckpointError, match="played with other settings"),
    ):
        agent.play_resumable(partial, 3, 6)


def test_a_partial_episode_of_the_earlier_format_goes_on(tmp_path):
    """Partial episodes saved before they recorded their setup and the optimiser's carry
    (warm_start and best only) still continue, to the uninterrupted episode's result."""
    import io
    import json

    from prhea.config import PlannerConfig
    from prhea.evaluate import PlannerAgent

    partial = tmp_path / "episode0.partial.npz"
    with PlannerAgent("Hopper-v5", PlannerConfig(horizon=4, generations=2), threads=1) as agent:
        whole = agent.play(seed=3, max_steps=10)
        with pytest.raises(KeyboardInterrupt):
            agent.play_resumable(partial, 3, 10, on_step=_stop_at(5), every_s=0)
        with np.load(partial) as f:
            header = json.loads(f["header"].tobytes())
            del header["setup"]
            old = {k.removeprefix("planner/"): f[k] for k in f.files if k != "header"}
        buffer = io.BytesIO()
        np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **old)
        partial.write_bytes(buffer.getvalue())
        resumed = agent.play_resumable(partial, 3, 10)
    np.testing.assert_array_equal(resumed.actions, whole.actions)


def test_a_training_given_another_budget_goes_on_to_it_and_plays_again(tmp_path):
    algo = (
        "[[algos]]\nname = 'p'\nalgo = 'prhea'\nhorizon = 4\ngenerations = 2\n"
        "train = { horizon = 4, generations = 2, replay_start = 40, batch_size = 8, "
        "updates_per_cycle = 2, max_episode_steps = 20 }\n"
    )
    grid = HEAD + "episodes = 1\nmax_steps = 4\n" + algo
    out, direct = tmp_path / "exp", tmp_path / "direct"
    job = out / "Hopper-v5/p/seed0"
    (first,) = jobs_of(load_grid(write(tmp_path, grid + "budget = 1200\n", "a.toml")))
    experiment.run_job(first, job, 1)  # as the grid runs it, without the process pool
    played = json.loads((job / "results.json").read_text())["episodes"]
    longer = load_grid(write(tmp_path, grid + "budget = 3000\n", "b.toml"))
    assert changed_jobs(jobs_of(longer), out) == {}  # no change to refuse: it trains on
    (result,) = run_experiment(longer, out)
    straight = experiment.run_job(jobs_of(longer)[0], direct / "Hopper-v5/p/seed0", 1)

    def returns(episodes):
        return [e["return"] for e in episodes]

    assert result["budget"] == 3000
    assert returns(result["episodes"]) == returns(straight["episodes"])
    assert returns(result["episodes"]) != returns(played)  # the new networks played again

    def rows(folder):
        lines = (folder / "Hopper-v5/p/seed0/train/progress.csv").read_text().splitlines()
        header = lines[0].split(",")
        keep = [i for i, name in enumerate(header) if name not in WALL_COLUMNS]
        return [[line.split(",")[i] for i in keep] for line in lines[1:]]

    assert rows(out) == rows(direct) and len(rows(out)) >= 3
    with (
        np.load(job / "train/checkpoint.npz") as a,
        np.load(direct / "Hopper-v5/p/seed0/train/checkpoint.npz") as b,
    ):
        params = [k for k in a.files if k.startswith("params/")]
        assert params and all(np.array_equal(a[k], b[k]) for k in params)
    # fewer steps than it has simulated cannot be undone: that is a change
    shorter = load_grid(write(tmp_path, grid + "budget = 600\n", "c.toml"))
    assert changed_jobs(jobs_of(shorter), out) == {"Hopper-v5/p/seed0": ["budget 3000 -> 600"]}
