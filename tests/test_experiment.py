"""`prhea experiment` and `prhea report` on a tiny grid."""

import contextlib
import csv
import importlib.util
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).parents[1] / "examples"


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=600
    )


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    """examples/tiny.toml played once on the local pool, for the tests below to copy: the
    tests that share it are one xdist group, so that one worker runs the grid once."""
    out = tmp_path_factory.mktemp("tiny") / "exp"
    result = run_cli("experiment", str(EXAMPLES / "tiny.toml"), "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out, result.stderr


@pytest.mark.xdist_group("tiny-grid")
def test_tiny_grid_runs_skips_finished_jobs_and_reports(tmp_path, tiny_grid):
    out = tmp_path / "exp"
    shutil.copytree(tiny_grid[0], out)
    assert "4/4 jobs done" in tiny_grid[1] and "left=0 s" in tiny_grid[1]  # progress bar
    finished = sorted(out.glob("*/*/seed*/results.json"))
    assert len(finished) == 4  # 1 task x 2 algorithms x 2 seeds
    for path in finished:
        data = json.loads(path.read_text())
        assert len(data["episodes"]) == 2
    assert list(out.glob("Hopper-v5/prhea-h5/seed*/train/checkpoint.npz"))
    stamps = [p.stat().st_mtime for p in finished]
    started = time.perf_counter()
    again = run_cli("experiment", str(EXAMPLES / "tiny.toml"), "--out", str(out), "--no-progress")
    assert again.returncode == 0, again.stderr
    assert time.perf_counter() - started < 30  # nothing reruns
    assert [p.stat().st_mtime for p in finished] == stamps
    status = run_cli("experiment", str(EXAMPLES / "tiny.toml"), "--out", str(out), "--status")
    assert status.returncode == 0, status.stderr
    assert status.stdout.splitlines()[-1] == "4 of 4 jobs finished"
    assert "Hopper-v5/prhea-h5/seed1  finished, training 30,000/30,000 steps" in status.stdout
    report = run_cli("report", str(out))
    assert report.returncode == 0, report.stderr
    assert "report: videos" in report.stderr  # its progress bar
    if "offscreen rendering failed" not in report.stderr:
        assert "2/2" in report.stderr
    typo = run_cli("report", str(out), "--trace-task", "Hopper", "--no-videos")
    assert typo.returncode == 2 and len(typo.stderr.strip().splitlines()) == 1, typo.stderr
    assert "--trace-task Hopper: no finished job" in typo.stderr
    table = (out / "tables.md").read_text()
    assert "| Hopper-v5 |" in table and "rhea-h5" in table and "prhea-h5" in table
    assert "285 +- 14" in table  # the paper's RHEA H=20 number, in Table I
    assert "p-RHEA trained for Hopper-v5 (prhea-h5) 0.03M simulator steps" in table
    assert "Job time, summed over the 4 finished jobs" in table
    # 30,000 steps end long before replay_start: the report says the networks never learned
    assert "Never learned: Hopper-v5/prhea-h5/seed0, Hopper-v5/prhea-h5/seed1." in table
    job_time = table.split("## Job time")[1].splitlines()
    row = next(line for line in job_time if line.startswith("| Hopper-v5 |"))
    assert row.count(", 2 jobs") == 2 and "training), 2 jobs" in row  # p-RHEA trained
    assert "### Hopper-v5" in table  # the budget table: steps per executed action
    rows = list(csv.DictReader((out / "summary.csv").open()))  # the same, for a reader's tools
    assert [(r["task"], r["algo"], r["seeds"], r["episodes"]) for r in rows] == [
        ("Hopper-v5", "rhea-h5", "0 1", "4"),
        ("Hopper-v5", "prhea-h5", "0 1", "4"),
    ]
    for row in rows:
        played = [
            json.loads((out / "Hopper-v5" / row["algo"] / f"seed{s}" / "results.json").read_text())
            for s in (0, 1)
        ]
        returns = [e["return"] for r in played for e in r["episodes"]]
        assert float(row["return_mean"]) == pytest.approx(np.mean(returns), rel=1e-5)
    elsewhere = tmp_path / "docs" / "results"
    moved = run_cli("report", str(out), "--out", str(elsewhere), "--no-videos")
    assert moved.returncode == 0, moved.stderr
    assert (elsewhere / "tables.md").read_text() == table
    # a grid stopped in a job's second episode: the report shows what that job played
    from prhea.report import ReportError, load_results, tables, unfinished_jobs

    stopped = tmp_path / "stopped"  # a copy: the checks below use the finished grid
    shutil.copytree(out, stopped)
    job = stopped / "Hopper-v5" / "prhea-h5" / "seed1"
    first = json.loads((job / "episodes" / "episode0.json").read_text())["return"]
    (job / "results.json").unlink()
    (job / "episodes" / "episode1.json").unlink()
    text = tables(load_results(stopped), unfinished=unfinished_jobs(stopped))
    assert f"; 1 more job not finished (1 of 2 episodes so far: {first:.1f}) |" in text
    (stopped / "Hopper-v5" / "prhea-h5" / "seed0" / "results.json").unlink()
    text = tables(load_results(stopped), unfinished=unfinished_jobs(stopped))
    assert "| not finished yet (2 jobs; 3 of 4 episodes so far: " in text
    for path in stopped.glob("*/*/seed*/results.json"):  # no job finished: a report says so
        path.unlink()
    with pytest.raises(ReportError, match=r"its 4 jobs have played \d+ evaluation episodes so"):
        load_results(stopped)
    for figure in ("scores.png", "budget.png", "curves.png", "reward_trace.png"):
        assert (elsewhere / figure).stat().st_size > 0
    assert (out / "curves.png").stat().st_size > 0
    assert (out / "reward_trace.png").stat().st_size > 0  # the grid has no Swimmer: Hopper
    if "offscreen rendering failed" not in report.stderr:
        import imageio.v3 as iio

        for algo in ("rhea-h5", "prhea-h5"):
            frames = iio.imread(out / "videos" / f"Hopper-v5-{algo}.mp4")
            assert frames.shape[0] == 16  # the reset frame and 15 steps
        # a rerun keeps the videos of unchanged trajectories and renders the others again
        made = {p: p.stat().st_mtime_ns for p in (out / "videos").glob("*.mp4")}
        first = out / "Hopper-v5/rhea-h5/seed0/episodes/episode0.npz"
        with np.load(first) as f:
            arrays = dict(f)
        np.savez(first, **{**arrays, "seed": arrays["seed"] + 1})  # another trajectory
        assert run_cli("report", str(out)).returncode == 0
        assert sorted((out / "videos").glob("*.mp4")) == sorted(made)
        kept = {p for p in made if p.stat().st_mtime_ns == made[p]}
        assert kept == {out / "videos/Hopper-v5-prhea-h5.mp4"}
        # a video of an earlier report (a job gone, another grid) goes; a file of one's own stays
        sources_path = out / "videos" / "sources.json"
        sources = json.loads(sources_path.read_text())
        (out / "videos" / "Walker2d-v5-gone.mp4").write_bytes(b"an old report's")
        sources_path.write_text(json.dumps({**sources, "Walker2d-v5-gone.mp4": "x 320x240"}))
        (out / "videos" / "mine.mp4").write_bytes(b"not the report's")
        assert run_cli("report", str(out)).returncode == 0
        assert not (out / "videos" / "Walker2d-v5-gone.mp4").exists()
        assert (out / "videos" / "mine.mp4").exists()
        assert json.loads(sources_path.read_text()) == sources


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("not toml [", "cannot read grid"),
        ("tasks = ['Hopper-v5']\nseeds = [0]", "needs at least one [[algos]] table"),
        (
            "tasks = ['Nope-v5']\nseeds = [0]\n[[algos]]\nname='a'\nalgo='rhea'",
            "grid.toml: tasks: unknown environment 'Nope-v5'",
        ),
        ("tasks = ['Hopper-v5']\nseeds = [0]\n[[algos]]\nname='a'\nalgo='sac'", "rhea, prhea, ppo"),
        (
            "tasks = ['Hopper-v5']\nseeds = [0]\n[[algos]]\nname='a'\nalgo='prhea'\nbudget = 1e6",
            "got 1000000.0 (TOML reads 1e6 as a float: write 1_000_000)",
        ),
        (
            "tasks = ['Hopper-v5']\nseeds = [0]\nepisodes = { 'Hopper-v5' = 3 }\n[[algos]]\n"
            "name='a'\nalgo='rhea'",
            "tables per task are for the [[algos]] tables' episodes",
        ),
        ("tasks = ['Hopper-v5']\nseeds = [0, 0]\n[[algos]]\nname='a'\nalgo='rhea'", "seed listed"),
        (
            "tasks = ['Hopper-v5']\nseeds = [0]\n[[algos]]\nname='a'\nalgo='rhea'\n"
            "[[algos]]\nname='a'\nalgo='prhea'",
            "algo name listed twice: a",
        ),
    ],
)
def test_bad_grids_get_one_line(tmp_path, content, needle):
    grid = tmp_path / "grid.toml"
    grid.write_text(content)
    result = run_cli("experiment", str(grid), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert needle in result.stderr


def test_report_of_an_empty_directory_is_one_line(tmp_path):
    result = run_cli("report", str(tmp_path))
    assert result.returncode == 2 and "no finished jobs" in result.stderr


@pytest.mark.xdist_group("tiny-grid")
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed")
def test_ray_gives_the_same_results_as_the_local_pool(tmp_path, tiny_grid):
    shutil.copytree(tiny_grid[0], tmp_path / "local")
    ray = run_cli(
        "experiment", str(EXAMPLES / "tiny.toml"), "--out", str(tmp_path / "ray"), "--ray"
    )
    assert ray.returncode == 0, ray.stderr
    tables = {}
    for name in ("local", "ray"):
        out = tmp_path / name
        assert run_cli("report", str(out), "--no-videos").returncode == 0
        # all but the wall times: the job-time section and the budget tables' last column
        text = (out / "tables.md").read_text().split("## Job time")[0]
        head, budget = text.split("## Return against simulator budget")
        assert "wall s per episode |" in budget
        tables[name] = head.splitlines() + [
            line.rsplit("|", 2)[0] if line.startswith("|") else line for line in budget.splitlines()
        ]
        # the Ray tasks' files came back into the experiment directory
        assert list(out.glob("Hopper-v5/prhea-h5/seed*/train/checkpoint.npz"))
    assert tables["ray"] == tables["local"]
    for path in sorted((tmp_path / "local").glob("*/*/seed*/results.json")):
        local = json.loads(path.read_text())
        ray = json.loads((tmp_path / "ray" / path.relative_to(tmp_path / "local")).read_text())
        assert [e["return"] for e in ray["episodes"]] == [e["return"] for e in local["episodes"]]


def test_a_local_ray_runs_its_tasks_at_the_users_priority():
    ray = pytest.importorskip("ray")
    from prhea.experiment import _init_ray

    _init_ray(ray, "local")
    try:
        # (a lambda travels by value: the workers cannot import this test module)
        niceness = ray.remote(lambda: os.nice(0))
        assert ray.get(niceness.remote(), timeout=300) == os.nice(0)
    finally:
        ray.shutdown()


def test_a_ray_address_that_nothing_answers_is_refused_in_one_line(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    grid = str(EXAMPLES / "tiny.toml")
    result = run_cli("experiment", grid, "--out", str(out), "--ray", "127.0.0.1:1", "--no-progress")
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "--ray 127.0.0.1:1: no Ray cluster answers there" in result.stderr


@pytest.mark.parametrize("ray_address", [None, "local"])
def test_a_failing_job_does_not_stop_the_others(tmp_path, ray_address):
    if ray_address is not None:
        pytest.importorskip("ray")
    from prhea.experiment import ExperimentError, load_grid, run_experiment

    grid = tmp_path / "grid.toml"
    grid.write_text(
        "tasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        "[[algos]]\nname = 'p'\nalgo = 'prhea'\npriority = 1\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 3\ngenerations = 1\n"
    )
    out = tmp_path / "out"
    broken = out / "Hopper-v5/p/seed0/train"
    broken.mkdir(parents=True)
    (broken / "checkpoint.npz").write_bytes(b"not a checkpoint")  # the p-RHEA job fails first
    with pytest.raises(ExperimentError) as failed:
        run_experiment(load_grid(grid), out, workers=1, ray_address=ray_address)
    message = str(failed.value)
    assert message.startswith("1 of 2 jobs failed, the other finished (Hopper-v5/p/seed0: ")
    assert "CheckpointError" in message and "\n" not in message
    assert (out / "Hopper-v5/r/seed0/results.json").exists()  # played after the failure


def test_an_unreadable_job_file_is_one_error_before_any_work(tmp_path):
    from prhea.experiment import ExperimentError, load_grid, run_experiment

    grid = tmp_path / "grid.toml"
    grid.write_text("tasks = ['Hopper-v5']\nseeds = [0]\n[[algos]]\nname = 'p'\nalgo = 'prhea'\n")
    train = tmp_path / "out/Hopper-v5/p/seed0/train"
    train.mkdir(parents=True)
    for text, needle in (("{}", "holds no training config"), ("{", "is unreadable")):
        (train / "config.json").write_text(text)
        with pytest.raises(ExperimentError, match=needle):
            run_experiment(load_grid(grid), tmp_path / "out", workers=1)


def test_a_damaged_results_or_episode_file_is_one_error_that_says_how_to_recover(tmp_path):
    from prhea.experiment import ExperimentError, grid_status, load_grid, run_experiment
    from prhea.report import ReportError, load_results, reward_trace

    grid_path = tmp_path / "grid.toml"
    grid_path.write_text(
        "tasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 3\ngenerations = 1\n"
    )
    grid, out = load_grid(grid_path), tmp_path / "out"
    run_experiment(grid, out, workers=1)
    results = out / "Hopper-v5/r/seed0/results.json"
    played = json.loads(results.read_text())
    for text, needle in (("{", "is unreadable"), ("{}", "no list of episodes"), ("[]", "no list")):
        results.write_text(text)
        for read in (
            lambda: run_experiment(grid, out, workers=1),
            lambda: grid_status(grid, out),
            lambda: load_results(out),
        ):
            with pytest.raises(ExperimentError, match=needle) as failed:
                read()
            assert "delete it, and rerun the grid" in str(failed.value)
    results.write_text('{"episodes": []}')  # what the report reads of it, named
    with pytest.raises(ExperimentError, match="lacks task, algo, kind, seed; delete it"):
        load_results(out)
    # as the message says: without it, a rerun writes it again from the episode's files
    results.unlink()
    run_experiment(grid, out, workers=1)
    assert json.loads(results.read_text())["episodes"] == played["episodes"]
    episode = out / "Hopper-v5/r/seed0/episodes/episode0.npz"
    episode.write_bytes(episode.read_bytes()[:300])
    with pytest.raises(ReportError, match="episode0.npz is unreadable .* plays that episode"):
        reward_trace(out, load_results(out), "Hopper-v5", tmp_path / "trace.png")


def test_an_interrupted_job_replays_only_its_unfinished_episodes(tmp_path, monkeypatch):
    from prhea import evaluate
    from prhea.experiment import Algo, Job, run_job

    job = Job("Hopper-v5", Algo("rhea-h5", "rhea", horizon=5, generations=2), 0, 3, 10)
    first = run_job(job, tmp_path / "job", threads=1)
    # as if the job had been stopped during its third episode
    (tmp_path / "job" / "results.json").unlink()
    (tmp_path / "job" / "episodes" / "episode2.json").unlink()
    played = []
    real = evaluate.play_episode
    monkeypatch.setattr(evaluate, "play_episode", lambda *a, **k: played.append(a) or real(*a, **k))
    again = run_job(job, tmp_path / "job", threads=1)
    assert len(played) == 1
    assert [e["return"] for e in again["episodes"]] == [e["return"] for e in first["episodes"]]


def test_job_cost_bounds_the_simulator_steps_of_a_job():
    from prhea.experiment import Algo, Job, job_cost

    # Hopper: D = 5 x 3 = 15, NP = 4 + floor(3 ln 15) = 12; an episode is 10 x 2 x 12 x 5
    rhea = job_cost(Job("Hopper-v5", Algo("r", "rhea", horizon=5, generations=2), 0, 3, 10))
    assert (rhea.training, rhea.episode_bound, rhea.episodes) == (0, 1200, 3)
    algo = Algo("p", "prhea", horizon=5, generations=2, budget={"Hopper-v5": 30_000})
    assert job_cost(Job("Hopper-v5", algo, 0, 3, 10)).training == 30_000
    # a task the grid gives no budget gets the paper's
    assert job_cost(Job("Swimmer-v5", algo, 0, 1, 10)).training == 50_000_000


def test_time_left_counts_the_candidates_icem_simulates(tmp_path):
    # planners.toml's Swimmer: an iCEM episode that used its whole bound made an unplayed
    # CMA-ES job's episodes read at a third of theirs, since iCEM's population shrinks
    from prhea.experiment import Algo, Job, TimeLeft, job_cost

    # Swimmer: D = 5 x 2 = 10, NP = 20 given; iCEM asks for int(20 x 1.25^-g), at least
    # 2 x 4 elites: 20, 16, 12, 10 over NG = 4 (CMA-ES: 4 x 20)
    icem = Algo(
        "i", "rhea", horizon=5, generations=4, planner={"optimizer": "icem", "population_size": 20}
    )
    cmaes = Algo("c", "rhea", horizon=5, generations=4, planner={"population_size": 20})
    jobs = [Job("Swimmer-v5", algo, 0, 2, 10) for algo in (icem, cmaes)]
    assert [job_cost(job).episode_bound for job in jobs] == [10 * 5 * 58, 10 * 5 * 80]
    (tmp_path / jobs[0].key / "episodes").mkdir(parents=True)
    episode = {"sim_steps": 10 * 5 * 58, "wall_s": 1.0}  # Swimmer never falls
    (tmp_path / jobs[0].key / "episodes" / "episode0.json").write_text(json.dumps(episode))
    expected = {job.key: steps for job, _, steps in TimeLeft(jobs, tmp_path).jobs_files()}
    assert expected == {jobs[0].key: 10 * 5 * 58, jobs[1].key: 10 * 5 * 80}


def test_training_progress_ignores_a_row_being_written(tmp_path):
    from prhea.experiment import training_progress

    path = tmp_path / "progress.csv"
    assert training_progress(tmp_path) == (0, 0.0)  # no run yet
    path.write_text("sim_steps,executed_steps,wall_s\n")
    assert training_progress(tmp_path) == (0, 0.0)
    path.write_text("sim_steps,executed_steps,wall_s\n9000,40,3.5\n21")
    assert training_progress(tmp_path) == (9000, 3.5)
    rows = "".join(f"{i},1,{i / 1000}\n" for i in range(0, 10**6, 7))
    path.write_text("sim_steps,executed_steps,wall_s\n" + rows)
    assert training_progress(tmp_path) == (999_999, 999.999)  # the last whole row, from the tail


def test_time_left_from_the_jobs_files(tmp_path):
    from prhea.experiment import Algo, Job, TimeLeft

    def play(folder, i, sim_steps, wall_s):
        (folder / "episodes").mkdir(parents=True, exist_ok=True)
        summary = {"sim_steps": sim_steps, "wall_s": wall_s}
        (folder / "episodes" / f"episode{i}.json").write_text(json.dumps(summary))

    algo = Algo("r", "rhea", horizon=5, generations=2)
    jobs = [Job("Hopper-v5", algo, seed, 3, 10) for seed in (0, 1)]  # 1200 steps at most
    time_left = TimeLeft(jobs, tmp_path)
    w = time_left.step_seconds["Hopper-v5"]  # seconds per simulator step
    done, left = time_left.work()
    assert done == 0 and left == {j.key: pytest.approx(3 * 1200 * w) for j in jobs}
    assert math.isnan(time_left.seconds(slots=2))  # nothing recorded gives a speed yet
    # seed 0 played an episode that ended early, in 10 s: the other five are expected to
    # cost as much, the mean of this task and algorithm's episodes
    play(tmp_path / jobs[0].key, 0, 300, wall_s=10.0)
    done, left = time_left.work()
    assert done == pytest.approx(300 * w)
    assert left[jobs[0].key] == pytest.approx(2 * 300 * w)
    assert left[jobs[1].key] == pytest.approx(3 * 300 * w)
    assert time_left.recorded_speed() == pytest.approx(30 * w)  # 300 w per 10 s
    # 1500 w at 30 w/s on each of 2 workers is 25 s, but seed 1's 900 w on one takes 30 s
    assert time_left.seconds(slots=2) == pytest.approx(30.0)
    assert time_left.seconds(slots=1) == pytest.approx(50.0)
    # seed 1 finished, its 900 w in 60 s: 1200 w in 70 s, and seed 0's 600 w are left
    (tmp_path / jobs[1].key).mkdir(parents=True)
    (tmp_path / jobs[1].key / "results.json").write_text(
        json.dumps({"episodes": [{"sim_steps": 300, "wall_s": 20.0}] * 3})
    )
    assert time_left.seconds(slots=2) == pytest.approx(600 / (1200 / 70))
    (tmp_path / jobs[0].key / "results.json").write_text(
        json.dumps({"episodes": [{"sim_steps": 300, "wall_s": 10.0}] * 3})
    )
    assert time_left.seconds(slots=2) == 0.0  # all finished


def test_time_left_expects_an_unplayed_planner_to_use_the_share_its_task_uses(tmp_path):
    from prhea.experiment import Algo, Job, TimeLeft

    # Hopper's RHEA H=5 episodes are bounded by 10 x 2 x 12 x 5 = 1200 steps, H=10's by
    # 10 x 2 x 14 x 10 = 2800 (NP = 4 + floor(3 ln 30) = 14)
    short = Job("Hopper-v5", Algo("h5", "rhea", horizon=5, generations=2), 0, 1, 10)
    long = Job("Hopper-v5", Algo("h10", "rhea", horizon=10, generations=2), 0, 2, 10)
    ppo = Job("Hopper-v5", Algo("ppo", "ppo", budget={"*": 1000}), 0, 1, 10)
    swimmer = Job("Swimmer-v5", Algo("h10", "rhea", horizon=10, generations=2), 0, 1, 10)
    time_left = TimeLeft([short, long, ppo, swimmer], tmp_path)
    bounds = {job.key: time_left.costs[job.key].episode_bound for job in (long, swimmer)}
    assert bounds[long.key] == 2800
    (tmp_path / short.key / "episodes").mkdir(parents=True)
    episode = {"sim_steps": 300, "wall_s": 10.0}  # it fell: a quarter of its bound
    (tmp_path / short.key / "episodes" / "episode0.json").write_text(json.dumps(episode))
    expected = {row[0].key: row[2] for row in time_left.jobs_files()}
    assert expected[long.key] == pytest.approx(0.25 * 2800)  # per episode: 700 steps
    assert expected[ppo.key] == 10  # PPO plays one env step per step, as bounded
    assert expected[swimmer.key] == bounds[swimmer.key]  # another task: its whole bound
    # --only h10: the jobs left out still give the share and the speed
    every = [short, long, ppo, swimmer]
    selected = TimeLeft([long], tmp_path, every)
    rows = selected.jobs_files()
    assert [(job.key, steps) for job, _, steps in rows] == [(long.key, expected[long.key])]
    assert selected.recorded_speed(rows) == pytest.approx(time_left.recorded_speed())
    assert selected.seconds(slots=1) == pytest.approx(
        time_left.work()[1][long.key] / time_left.recorded_speed()
    )


def test_status_and_time_left_count_an_episode_under_way(tmp_path):
    # an RHEA H=50 Humanoid episode runs for hours, saving a partial file as it goes
    from prhea.experiment import Algo, Job, TimeLeft, grid_status
    from prhea.grid import Grid

    algo = Algo("r", "rhea", horizon=5, generations=2)
    job = Job("Hopper-v5", algo, 0, 2, 10)  # bound: 10 x 2 x 12 x 5 = 1200 steps
    episodes = tmp_path / job.key / "episodes"
    episodes.mkdir(parents=True)

    def partial(steps, sim_steps):
        header = json.dumps({"seed": 10000, "sim_steps": sim_steps, "wall_s": 5.0}).encode()
        np.savez(
            episodes / "episode0.partial.npz",
            header=np.frombuffer(header, np.uint8),
            rewards=np.ones(steps),
            actions=np.zeros((steps, 3)),
        )

    partial(4, 480)
    time_left = TimeLeft([job], tmp_path)
    ((_, files, per_episode),) = time_left.jobs_files()
    assert files.started and not files.finished and files.partial == (4, 480, 4.0)
    assert per_episode == 1200  # nothing finished: the whole bound
    w = time_left.step_seconds["Hopper-v5"]
    done, left = time_left.work()
    assert done == pytest.approx(480 * w)  # the partial's steps are done work
    assert left[job.key] == pytest.approx((1200 - 480 + 1200) * w)
    grid = Grid("g", ("Hopper-v5",), (algo,), (0,), 2, 10)
    (line, _) = grid_status(grid, tmp_path)
    assert "started, episodes 0/2, episode 1 at step 4 (4.0 so far)" in line


def test_time_left_counts_a_long_running_planner_job_at_its_own_pace(tmp_path):
    """Ant's RHEA H=50 steps cost three times its H=20 steps or more: once a planner's job
    has run for ten minutes, its work left is counted at its own pace, not the grid's."""
    from prhea.experiment import Algo, Job, TimeLeft

    algo = Algo("r", "rhea", horizon=5, generations=2)
    quick, slow = (Job("Hopper-v5", algo, seed, 2, 10) for seed in (0, 1))  # 1200 at most
    (tmp_path / quick.key / "episodes").mkdir(parents=True)
    episode = {"sim_steps": 300, "wall_s": 10.0}
    (tmp_path / quick.key / "episodes" / "episode0.json").write_text(json.dumps(episode))
    episodes = tmp_path / slow.key / "episodes"
    episodes.mkdir(parents=True)
    header = json.dumps({"seed": 10001, "sim_steps": 480, "wall_s": 640.0}).encode()
    np.savez(
        episodes / "episode0.partial.npz",
        header=np.frombuffer(header, np.uint8),
        rewards=np.ones(4),
        actions=np.zeros((4, 3)),
    )
    time_left = TimeLeft([quick, slow], tmp_path)
    w = time_left.step_seconds["Hopper-v5"]
    speed = time_left.recorded_speed()
    assert speed == pytest.approx((300 + 480) * w / 650)
    done, left = time_left.work()
    assert done == pytest.approx((300 + 480) * w)
    # quick (10 s of record) at the grid's speed: one more 300-step episode
    assert left[quick.key] == pytest.approx(300 * w)
    # slow: past its expected 300 steps, so up to its bound, then one more expected
    # episode, all at its own pace: 640 s for 480 w, 1.6 times the grid's
    pace = 640 * speed / (480 * w)
    assert pace == pytest.approx(1.6)
    assert left[slow.key] == pytest.approx(((1200 - 480) + 300) * w * pace)
    assert time_left.seconds(slots=1) == pytest.approx((300 * w + left[slow.key]) / speed)


def test_time_left_weighs_ppo_training_by_its_own_wall_time_per_step(tmp_path):
    from prhea.experiment import Algo, Job, TimeLeft
    from prhea.timeleft import PPO_STEP_SECONDS

    rhea = Job("Hopper-v5", Algo("r", "rhea", horizon=5, generations=2), 0, 1, 10)
    ppo = [Job("Hopper-v5", Algo("ppo", "ppo", budget={"*": 1000}), seed, 1, 10) for seed in (0, 1)]
    time_left = TimeLeft([rhea, *ppo], tmp_path)
    w = time_left.step_seconds["Hopper-v5"]
    _, left = time_left.work()
    # before any PPO training is recorded: the benchmark's wall seconds per step, at speed 1
    assert left[ppo[0].key] == pytest.approx(1000 * PPO_STEP_SECONDS + 10 * w)
    # the planner played 300 steps in 10 s (30 w/s); PPO seed 0 trained 400 steps in 8 s
    (tmp_path / rhea.key / "episodes").mkdir(parents=True)
    episode = {"sim_steps": 300, "wall_s": 10.0}
    (tmp_path / rhea.key / "episodes" / "episode0.json").write_text(json.dumps(episode))
    (tmp_path / ppo[0].key / "train").mkdir(parents=True)
    (tmp_path / ppo[0].key / "train" / "progress.csv").write_text(
        "sim_steps,executed_steps,wall_s\n400,400,8.0\n"
    )
    _, left = time_left.work()
    ppo_step = 8.0 / 400 * 30 * w  # 0.02 s per step, as work at the planners' speed
    assert left[ppo[0].key] == pytest.approx(600 * ppo_step + 10 * w)
    assert left[ppo[1].key] == pytest.approx(1000 * ppo_step + 10 * w)
    # at the grid's speed, seed 1's training reads 1000 x 0.02 s = 20 s
    assert time_left.recorded_speed() == pytest.approx(30 * w)
    assert 1000 * ppo_step / time_left.recorded_speed() == pytest.approx(20.0)


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(math.nan, "?"), (4.4, "4 s"), (89.4, "89 s"), (90, "2 min"), (5399, "90 min"),
     (5400, "1 h 30 min"), (11_100, "3 h 05 min"), (math.inf, "?"), (-3, "0 s"),
     (359_999, "100 h 00 min"), (360_000, "4 days"), (1.4e16, "4.4e+08 years")],
)  # fmt: skip
def test_time_left_reads_like_a_duration(seconds, text):
    from prhea.experiment import duration_text

    assert duration_text(seconds) == text


def test_tables_put_ours_beside_the_paper_only_where_the_settings_match():
    from prhea.report import tables

    def result(algo, kind, horizon, generations, seed, returns, max_steps=None):
        episodes = [{"return": r} for r in returns]
        return dict(
            task="Hopper-v5", algo=algo, kind=kind, seed=seed, horizon=horizon,
            generations=generations, episodes=episodes, max_steps=max_steps,
        )  # fmt: skip

    results = [
        result("rhea-h20", "rhea", 20, 20, 0, [300.0, 310.0]),
        result("rhea-h20", "rhea", 20, 20, 1, [320.0, 330.0]),
        result("rhea-short", "rhea", 50, 50, 0, [20.0], max_steps=15),  # not full episodes
        result("prhea-ng2", "prhea", 20, 2, 0, [1000.0]),
    ]
    text = tables(results)
    table_1, table_2, ours = text.split("## ")[1:]
    assert table_1.startswith("Table I") and table_2.startswith("Table II")
    row = next(line for line in table_1.splitlines() if line.startswith("| Hopper-v5"))
    # RHEA H=20: mean +- std over both seeds' episodes, beside Table I's 285 +- 14
    assert "| 315.0 +- 11.2 (2 seeds, 4 episodes) | 285 +- 14 |" in row
    # RHEA H=50 over 15-step episodes is not the paper's setting
    assert "| not the paper's settings (this grid's rhea-short) | 439 +- 82 |" in row
    row = next(line for line in table_2.splitlines() if line.startswith("| Hopper-v5"))
    # p-RHEA with NG=2 is not the paper's setting either
    assert row.endswith("| not the paper's settings (this grid's prhea-ng2) | 2795 +- 727 |")
    assert "| not in this grid | 2316 +- 796 |" in row  # no PPO job in this grid
    # the paper's number beside an algorithm with its settings only
    assert "| task | rhea-h20 | paper | rhea-short | prhea-ng2 |" in ours
    assert (
        "| Hopper-v5 | 315.0 +- 11.2 (2 seeds, 4 episodes) | 285 +- 14 | 20.0 +- 0.0 (1 seed, "
        "1 episode) | 1000.0 +- 0.0 (1 seed, 1 episode) |"
    ) in ours
    # p-RHEA with the paper's settings, trained for less than the paper's 10M
    results.append(result("prhea-h20", "prhea", 20, 5, 0, [2000.0, 2200.0]))
    text = tables(results, {("Hopper-v5", "prhea-h20"): [2_000_000]})
    row = next(line for line in text.split("## ")[2].splitlines() if line.startswith("| Hop"))
    assert row.endswith(
        "| 2100.0 +- 100.0 (1 seed, 2 episodes); trained 2M steps, the paper 10M | 2795 +- 727 |"
    )
    text = tables(results, {("Hopper-v5", "prhea-h20"): [10_000_000]})
    assert "| 2100.0 +- 100.0 (1 seed, 2 episodes) | 2795 +- 727 |" in text
    # PPO fills the PPO2 column at the paper's 1M env steps only; another optimiser than
    # CMA-ES is not the paper's RHEA; a job without results yet is counted as such
    ppo = dict(result("ppo", "ppo", None, None, 0, [2400.0]), budget=1_000_000)
    short = dict(result("ppo-short", "ppo", None, None, 0, [50.0]), budget=2048)
    mppi = dict(result("mppi", "rhea", 50, 50, 0, [400.0]), planner={"optimizer": "mppi"})
    waiting = dict(result("prhea-h20", "prhea", 20, 5, 1, []), budget=10_000_000)
    text = tables([*results, ppo, short, mppi], unfinished=[waiting])
    row = next(line for line in text.split("## ")[2].splitlines() if line.startswith("| Hop"))
    assert (
        "| not the paper's settings (this grid's rhea-short, mppi) | 439 +- 82 | 2400.0 +- 0.0 "
        "(1 seed, 1 episode) | 2316 +- 796 |" in row
    )
    assert "2100.0 +- 100.0 (1 seed, 2 episodes); 1 more job not finished | 2795 +- 727 |" in row
    assert "Hopper-v5 2410 +- 10" in text  # the Zoo's published PPO figure beside ours
    waiting_rhea = dict(result("rhea-h50", "rhea", 50, 50, 0, []))
    text = tables(results, unfinished=[waiting_rhea])
    assert "| not finished yet (1 job) | 439 +- 82 |" in text
    # the paper's settings on another model (an xml_file, ...) are not the paper's task
    own = dict(result("rhea-h50", "rhea", 50, 50, 0, [900.0]), env_kwargs={"xml_file": "x"})
    text = tables([*results, own])
    assert "| not the paper's settings (this grid's rhea-short, rhea-h50) | 439 +- 82 |" in text
    assert text.split("## ")[3].splitlines()[-1].endswith("| 900.0 +- 0.0 (1 seed, 1 episode) |")


def test_budget_tables_rank_algorithms_with_their_steps_per_executed_action():
    from prhea.report import budget_tables

    def result(task, algo, kind, episodes, **extra):
        episodes = [{"return": r, "length": n, "sim_steps": s} for r, n, s in episodes]
        return dict(
            task=task, algo=algo, kind=kind, seed=0, horizon=20, generations=20,
            episodes=episodes, **extra,
        )  # fmt: skip

    results = [
        result("Hopper-v5", "cmaes", "rhea", [(300.0, 100, 640_000), (340.0, 300, 1_920_000)]),
        result(
            "Hopper-v5", "mppi", "rhea", [(900.0, 200, 1_280_000)], planner={"optimizer": "mppi"}
        ),
        result("Swimmer-v5", "ppo", "ppo", [(50.0, 1000, 0)], budget=1_000_000),
    ]
    waiting = dict(result("Swimmer-v5", "cmaes", "rhea", []))
    text = budget_tables(results, unfinished=[waiting])
    hopper = text.split("### Hopper-v5")[1].split("###")[0].splitlines()
    rows = [line for line in hopper if line.startswith("| ") and "algorithm" not in line]
    # best mean return first; 2.56M steps over 400 actions; the optimiser in the settings
    assert (
        rows[0] == "| mppi | rhea H=20 NG=20 optimizer=mppi | 900.0 +- 0.0 (1 seed, 1 episode) "
        "| 6,400 | 200 | 0 |"
    )
    assert rows[1].startswith(
        "| cmaes | rhea H=20 NG=20 | 320.0 +- 20.0 (1 seed, 2 episodes) | 6,400 | 200 |"
    )
    swimmer = text.split("### Swimmer-v5")[1]
    assert "| 50.0 +- 0.0 (1 seed, 1 episode) | 0 | 1000 |" in swimmer  # PPO plans nothing
    assert "| cmaes | rhea H=20 NG=20 | not finished yet |" in swimmer


def test_a_grid_of_other_planners_reports_its_budget_tables_only(tmp_path):
    from prhea.report import write_report

    for algo, returns in (("mppi", [900.0, 700.0]), ("ps", [300.0])):
        job = tmp_path / "Hopper-v5" / algo / "seed0"
        job.mkdir(parents=True)
        episodes = [
            {"return": r, "length": 100, "sim_steps": 640_000, "wall_s": 9.0} for r in returns
        ]
        result = dict(
            task="Hopper-v5", algo=algo, kind="rhea", seed=0, horizon=20, generations=20,
            max_steps=300, planner={"optimizer": algo}, episodes=episodes,
        )  # fmt: skip
        (job / "results.json").write_text(json.dumps(result))
    write_report(tmp_path, with_videos=False)
    text = (tmp_path / "tables.md").read_text()
    assert "Table I" not in text and "not in this grid" not in text
    rows = [line for line in text.splitlines() if line.startswith(("| mppi", "| ps"))]
    assert rows[0].startswith("| mppi | rhea H=20 NG=20 optimizer=mppi | 800.0 +- 100.0")
    assert "| 6,400 | 100 | 9 |" in rows[0] and rows[1].startswith("| ps |")
    assert (tmp_path / "budget.png").stat().st_size > 0


def test_sigterm_stops_the_grid_and_its_running_training(tmp_path):
    """A batch system's SIGTERM to `prhea experiment` stops it like Ctrl-C: the running
    training checkpoints (for a rerun to resume) and no worker goes on, also when another
    worker is idle, its job done."""
    grid = tmp_path / "grid.toml"
    grid.write_text(
        'name = "sigterm"\ntasks = ["Hopper-v5"]\nseeds = [0]\nepisodes = 1\nmax_steps = 5\n'
        '[[algos]]\nname = "r"\nalgo = "rhea"\nhorizon = 5\ngenerations = 2\n'
        '[[algos]]\nname = "p"\nalgo = "prhea"\nhorizon = 5\ngenerations = 2\n'
        'budget = { "Hopper-v5" = 5000000 }\n'
    )
    out = tmp_path / "exp"
    command = [sys.executable, "-m", "prhea.cli", "experiment", str(grid), "--out", str(out)]
    process = subprocess.Popen(
        [*command, "--workers", "2", "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, which the test checks and kills
    )
    try:
        _stop_while_training(process, out / "Hopper-v5")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # whatever a failure left running


def _stop_while_training(process, task_dir):
    run, quick = task_dir / "p" / "seed0" / "train", task_dir / "r" / "seed0" / "results.json"
    deadline = time.monotonic() + 180
    while not quick.exists() or (
        not (run / "progress.csv").exists()
        or len((run / "progress.csv").read_text().splitlines()) < 2
    ):  # the RHEA job is done (its worker idle), the training has begun
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert (run / "checkpoint.npz").exists()
    assert not (run.parent / "results.json").exists()
    deadline = time.monotonic() + 10
    with pytest.raises(ProcessLookupError):  # no worker of the grid goes on
        while time.monotonic() < deadline:
            os.killpg(process.pid, 0)
            time.sleep(0.1)


def test_a_grid_runs_on_the_threads_it_is_given(tmp_path, monkeypatch):
    # `prhea experiment --threads N` holds a grid to N cores of a shared machine: its jobs
    # run WORKERS at a time (one per thread by default), on N / WORKERS threads each
    from concurrent.futures import Future

    from prhea import experiment
    from prhea.experiment import Algo, Grid, run_experiment, run_job

    pools, threads_given = [], []

    class Pool:  # runs each job here, at once, with the threads the grid gives it
        def __init__(self, max_workers, **kwargs):
            pools.append(max_workers)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, job, folder, out, threads):
            threads_given.append(threads)
            future = Future()
            future.set_result(run_job(job, Path(folder), threads))
            return future

    monkeypatch.setattr(experiment, "ProcessPoolExecutor", Pool)
    algo = Algo("r", "rhea", horizon=3, generations=1)
    grid = Grid("g", ("Hopper-v5",), (algo,), (0, 1, 2), episodes=1, max_steps=2)
    for cores, workers, expected in ((3, None, (3, [1, 1, 1])), (4, 2, (2, [2, 2, 2]))):
        pools.clear()
        threads_given.clear()
        out = tmp_path / f"out{cores}"
        assert len(run_experiment(grid, out, workers=workers, cores=cores)) == 3
        assert (pools[0], threads_given) == expected


def test_status_says_where_each_job_stands(tmp_path):
    from prhea.experiment import Algo, Grid, grid_status

    algo = Algo("r", "rhea", horizon=5, generations=2)
    grid = Grid("g", ("Hopper-v5",), (algo,), (0, 1), episodes=3, max_steps=10)
    # nothing recorded yet: a rough guess at raw MuJoCo's speed, every episode at full length
    *jobs, summary = grid_status(grid, tmp_path, workers=2)
    for seed, line in enumerate(jobs):
        assert line.startswith(f"Hopper-v5/r/seed{seed}  not started, episodes 0/3, left roughly ")
    assert summary.startswith("0 of 2 jobs finished; work left roughly ")
    assert summary.endswith("with every episode at full length: no job has recorded a speed yet)")
    (tmp_path / "Hopper-v5" / "r" / "seed0" / "episodes").mkdir(parents=True)
    summary = {"sim_steps": 1200, "wall_s": 60.0}  # a full-length episode took a minute
    (tmp_path / "Hopper-v5" / "r" / "seed0" / "episodes" / "episode0.json").write_text(
        json.dumps(summary)
    )
    lines = grid_status(grid, tmp_path, workers=2)
    assert lines[0] == "Hopper-v5/r/seed0  started, episodes 1/3, left about 2 min"
    assert lines[1] == "Hopper-v5/r/seed1  not started, episodes 0/3, left about 3 min"
    # 5 min of work; on 2 workers no less than seed 1's 3 min
    assert lines[2] == (
        "0 of 2 jobs finished; work left about 5 min on one worker at the speed recorded so "
        "far, about 3 min with 2 such workers"
    )


def test_status_of_a_training_job(tmp_path):
    from prhea.experiment import Algo, Grid, grid_status

    algo = Algo("p", "prhea", horizon=5, generations=2)  # the paper's budget, 10M
    grid = Grid("g", ("Hopper-v5",), (algo,), (0,), episodes=3, max_steps=10)
    run = tmp_path / "Hopper-v5" / "p" / "seed0" / "train"
    run.mkdir(parents=True)
    config = {"env_id": "Hopper-v5", "seed": 0, "budget": 0}
    (run / "config.json").write_text(json.dumps({"config": config}))
    # begun, no training episode finished yet; the run saved the paper's budget (0), 10M
    assert grid_status(grid, tmp_path)[0].startswith(
        "Hopper-v5/p/seed0  started, training 0/10M steps, episodes 0/3, left roughly "
    )
    (run / "progress.csv").write_text("sim_steps,executed_steps,wall_s\n2500000,900,100.0\n")
    line = grid_status(grid, tmp_path)[0]
    # 7.5M steps left at the 2.5M per 100 s recorded: 300 s, plus the episodes' bound
    assert line.startswith("Hopper-v5/p/seed0  started, training 2.5M/10M steps, episodes 0/3")
    assert line.endswith("left about 5 min")


def test_status_of_a_finished_training_given_a_larger_budget(tmp_path):
    from prhea.experiment import Algo, Grid, grid_status

    def grid(budget):
        algo = Algo("p", "prhea", horizon=5, generations=2, budget={"Hopper-v5": budget})
        return Grid("g", ("Hopper-v5",), (algo,), (0,), episodes=2, max_steps=10)

    job = tmp_path / "Hopper-v5" / "p" / "seed0"
    (job / "train").mkdir(parents=True)
    config = {"env_id": "Hopper-v5", "seed": 0, "budget": 1_000_000}
    (job / "train" / "config.json").write_text(json.dumps({"config": config}))
    (job / "train" / "progress.csv").write_text(
        "sim_steps,executed_steps,wall_s\n1000000,900,100.0\n"
    )
    episodes = [{"return": 1.0, "sim_steps": 1000, "wall_s": 1.0}] * 2
    (job / "results.json").write_text(json.dumps({"episodes": episodes}))
    assert grid_status(grid(1_000_000), tmp_path) == [
        "Hopper-v5/p/seed0  finished, training 1M/1M steps, episodes 2/2",
        "1 of 1 job finished",
    ]
    # a rerun trains on to 3M (2M steps left: 200 s at the recorded speed) and plays both
    # episodes again with the networks it ends with
    line, summary = grid_status(grid(3_000_000), tmp_path)
    assert line.startswith("Hopper-v5/p/seed0  started, training 1M/3M steps, episodes 0/2")
    assert line.endswith("left about 3 min") and summary.startswith("0 of 1 job finished")


def test_a_ray_jobs_error_names_the_jobs_folder_here_not_its_private_copy(tmp_path):
    from prhea.checkpoint import CheckpointError
    from prhea.experiment import _named_here

    private = "/tmp/prhea-job-t7t26f26/train/checkpoint.npz is not an .npz archive"
    named = _named_here(CheckpointError(private), tmp_path / "Hopper-v5/prhea/seed0")
    assert isinstance(named, CheckpointError)
    assert (
        str(named)
        == f"{tmp_path}/Hopper-v5/prhea/seed0/train/checkpoint.npz is not an .npz archive"
    )
    other = ValueError("no folder in this one")
    assert _named_here(other, tmp_path) is other


def test_a_stopped_local_ray_grid_keeps_its_running_jobs_episodes(tmp_path):
    # a Ray of this machine's own runs the jobs in the experiment directory: what a running
    # job finished stays when the grid is stopped (its task's private copy used to be lost)
    pytest.importorskip("ray")
    grid = tmp_path / "grid.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 50\nmax_steps = 20\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 5\ngenerations = 2\n"
    )
    out = tmp_path / "out"
    command = [sys.executable, "-m", "prhea.cli", "experiment", str(grid), "--out", str(out)]
    process = subprocess.Popen(
        [*command, "--ray", "--no-progress"], stderr=subprocess.PIPE, text=True
    )
    first = out / "Hopper-v5/r/seed0/episodes/episode0.json"
    deadline = time.perf_counter() + 240
    while not first.exists() and process.poll() is None and time.perf_counter() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=180)
    assert process.returncode == 130, stderr
    assert first.exists() and not (out / "Hopper-v5/r/seed0/results.json").exists()
    played = first.read_bytes()
    status = subprocess.run([*command, "--status"], capture_output=True, text=True)
    assert "Hopper-v5/r/seed0  started, episodes " in status.stdout, status.stdout
    assert first.read_bytes() == played


def test_a_stopped_ray_cluster_grid_gets_its_running_jobs_files_back(tmp_path):
    # On a cluster a task runs the job in a private folder of its node and sends the files
    # back when it ends. A stop asks the tasks to stop first: the training's checkpoint and
    # the evaluation's finished episodes come back (they used to be lost with the folder).
    # A Ray of this machine's own stands in for the cluster, its tasks made to run as a
    # cluster's do.
    pytest.importorskip("ray")
    import tempfile
    import uuid

    marker = f"stop{uuid.uuid4().hex[:8]}"
    grid = tmp_path / "grid.toml"
    grid.write_text(
        f"name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 50\nmax_steps = 20\n"
        f"[[algos]]\nname = '{marker}r'\nalgo = 'rhea'\nhorizon = 5\ngenerations = 2\n"
        f"[[algos]]\nname = '{marker}p'\nalgo = 'prhea'\nbudget = 1_000_000\nhorizon = 5\n"
    )
    out = tmp_path / "out"
    driver = (
        "import sys, prhea.experiment as e; e._shares_disk = lambda address: False; "
        "from prhea.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    args = ["experiment", str(grid), "--out", str(out), "--no-progress"]
    process = subprocess.Popen(
        [sys.executable, "-c", driver, *args, "--ray"], stderr=subprocess.PIPE, text=True
    )

    def private(name: str) -> list[Path]:  # the tasks' folders, found by their job.json
        return [
            p
            for p in Path(tempfile.gettempdir()).glob(f"prhea-job-*/{name}")
            if marker in (p.parents[len(Path(name).parts) - 1] / "job.json").read_text()
        ]

    deadline = time.perf_counter() + 300
    while process.poll() is None and time.perf_counter() < deadline:
        with contextlib.suppress(OSError):
            if private("episodes/episode0.json") and private("train/progress.csv"):
                break
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=240)
    assert process.returncode == 130, stderr
    played = out / f"Hopper-v5/{marker}r/seed0/episodes/episode0.json"
    assert played.exists() and not played.parents[1].joinpath("results.json").exists()
    trained = out / f"Hopper-v5/{marker}p/seed0/train"
    assert (trained / "checkpoint.npz").exists() and (trained / "progress.csv").exists()
    status = run_cli("experiment", str(grid), "--out", str(out), "--status")
    assert f"Hopper-v5/{marker}r/seed0  started, episodes " in status.stdout, status.stdout
    assert f"Hopper-v5/{marker}p/seed0  started, training " in status.stdout, status.stdout


def test_a_cluster_tasks_file_sync_sends_each_change_once(tmp_path):
    # A cluster's task sends its job's files to the driver while it runs: each new, changed
    # or removed file once, never what the driver gave it, an atomic write's temporary
    # file, the lock, or results.json (which marks the job finished and comes with the
    # task's return).
    from prhea.experiment import FileSink, FileSync

    (tmp_path / "train").mkdir()
    (tmp_path / "job.json").write_bytes(b"j")
    (tmp_path / "train/checkpoint.npz").write_bytes(b"c1")
    (tmp_path / "train/progress.csv").write_bytes(b"p1")
    (tmp_path / "train/.checkpoint.npz.x1y2.tmp").write_bytes(b"half")
    (tmp_path / ".lock").write_bytes(b"")
    (tmp_path / "results.json").write_bytes(b"{}")
    sink = FileSink()
    sync = FileSync(
        tmp_path, lambda files: sink.put("T/a/seed0", files), every_s=60, known={"job.json": b"j"}
    )
    assert sync.send_changed() == 2
    assert sync.send_changed() == 0
    (tmp_path / "train/progress.csv").write_bytes(b"p2")
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes/episode0.partial.npz").write_bytes(b"e0p")
    assert sync.send_changed() == 2
    (tmp_path / "episodes/episode0.partial.npz").unlink()
    (tmp_path / "episodes/episode0.json").write_bytes(b"e0")
    assert sync.send_changed() == 2
    assert sink.take("other") == {}
    assert sink.take("T/a/seed0") == {
        "T/a/seed0": {
            "train/checkpoint.npz": b"c1",
            "train/progress.csv": b"p2",
            "episodes/episode0.partial.npz": None,  # removed: the episode is over
            "episodes/episode0.json": b"e0",
        }
    }
    assert sink.take() == {}
    # what the task returns removes, beside its files, those the driver was sent before
    (tmp_path / "train/progress.csv").unlink()
    assert sync.removed({"job.json": b"j", "train/checkpoint.npz": b"c1"}) == [
        "episodes/episode0.json",
        "train/progress.csv",
    ]
    # a job whose task returned takes no late send
    sink.take("T/a/seed0", close=True)
    sink.put("T/a/seed0", {"train/progress.csv": b"old"})
    assert sink.take() == {}


def test_leaving_a_file_sync_waits_for_its_send_even_when_interrupted(tmp_path):
    # Ray's cancel interrupts the task's main thread; a send under way must still finish
    # before the task returns, or it would land after the task's newer files
    from prhea.experiment import FileSync

    (tmp_path / "progress.csv").write_bytes(b"p")
    started, release, sent = threading.Event(), threading.Event(), []

    def send(files):
        started.set()
        release.wait(30)
        sent.append(files)

    sync = FileSync(tmp_path, send, every_s=0.01)
    main = threading.main_thread().ident
    with pytest.raises(KeyboardInterrupt), sync:
        assert started.wait(30)
        threading.Timer(0.1, signal.pthread_kill, (main, signal.SIGINT)).start()
        threading.Timer(0.6, release.set).start()
    assert sent == [{"progress.csv": b"p"}]


def test_a_ray_tasks_files_land_in_the_order_the_job_wrote_them(tmp_path, monkeypatch):
    # so that a driver killed while it writes them leaves what a job killed there would:
    # progress rows no older than the checkpoint, no episode summary without its
    # trajectory, the training's files before the episodes, removals, results.json last
    import prhea.experiment as experiment

    written = []
    monkeypatch.setattr(experiment, "atomic_write_bytes", lambda path, data: written.append(path))
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes/episode1.partial.npz").write_bytes(b"p")
    files = {
        "results.json": b"{}",
        "episodes/episode1.partial.npz": None,
        "episodes/episode1.json": b"s",
        "episodes/episode1.npz": b"t",
        "train/checkpoint.npz": b"c",
        "train/progress.csv": b"r",
        "job.json": b"j",
    }
    experiment._write_tree(tmp_path, files)
    assert [str(p.relative_to(tmp_path)) for p in written] == [
        "train/progress.csv",
        "train/checkpoint.npz",
        "job.json",
        "episodes/episode1.npz",
        "episodes/episode1.json",
        "results.json",
    ]
    assert not (tmp_path / "episodes/episode1.partial.npz").exists()


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="the two jobs must run at once")
def test_a_ray_cluster_grid_whose_driver_is_killed_keeps_what_its_tasks_saved(tmp_path):
    # On a cluster the tasks send their jobs' changed files back while they run, so a
    # driver killed outright (kill -9, a lost node) keeps the finished episodes and the
    # last checkpoint that reached it, and the training resumes from it. A Ray of this
    # machine's own stands in for the cluster, its tasks made to run as a cluster's do.
    pytest.importorskip("ray")
    grid = tmp_path / "grid.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['Hopper-v5']\nseeds = [0]\nepisodes = 1000\nmax_steps = 20\n"
        "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 5\ngenerations = 2\n"
        "[[algos]]\nname = 'p'\nalgo = 'prhea'\nbudget = 1_000_000\nhorizon = 5\n"
        "[algos.train]\ncheckpoint_every_cycles = 2\n"
    )
    out = tmp_path / "out"
    driver = (
        "import sys, prhea.experiment as e; e._shares_disk = lambda address: False; "
        "e.SYNC_EVERY_S = e.PROGRESS_EVERY_S = 0.5; "
        "from prhea.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    args = ["experiment", str(grid), "--out", str(out), "--no-progress", "--ray"]
    process = subprocess.Popen(
        [sys.executable, "-c", driver, *args], stderr=subprocess.PIPE, text=True
    )
    played = out / "Hopper-v5/r/seed0/episodes/episode0.json"
    trained = out / "Hopper-v5/p/seed0/train"
    deadline = time.perf_counter() + 300
    while process.poll() is None and time.perf_counter() < deadline:
        if played.exists() and (trained / "checkpoint.npz").exists():
            break
        time.sleep(0.2)
    process.kill()
    _, stderr = process.communicate(timeout=60)
    assert played.exists() and (trained / "checkpoint.npz").exists(), stderr
    for job in ("r", "p"):  # both were running
        assert not (out / f"Hopper-v5/{job}/seed0/results.json").exists()
    from prhea.play import replay_return

    # the episode came whole: its trajectory replays to the return its summary reports
    replayed, _ = replay_return(played.with_suffix(".npz"))
    assert replayed == pytest.approx(json.loads(played.read_text())["return"], abs=1e-9)
    status = run_cli("experiment", str(grid), "--out", str(out), "--status")
    assert "Hopper-v5/r/seed0  started, episodes " in status.stdout, status.stdout
    assert "Hopper-v5/p/seed0  started, training " in status.stdout, status.stdout
    # the training goes on from the checkpoint that came back
    with np.load(trained / "checkpoint.npz", allow_pickle=False) as f:
        steps = json.loads(f["header"].tobytes().decode())["counters"]["sim_steps"]
    resumed = run_cli(
        "train", "--resume", str(trained), "--budget", str(steps + 1000), "--no-progress"
    )
    assert resumed.returncode == 0, resumed.stderr


HIDDEN_EXTRAS_DRIVER = (
    "import sys, importlib.util as u; real = u.find_spec; "
    "u.find_spec = lambda name, *a: None if name in sys.argv[1].split(',') else real(name, *a); "
    "from prhea.cli import main; sys.exit(main(sys.argv[2:]))"
)


@pytest.mark.parametrize(
    ("hidden", "grid_text", "extra", "needle"),
    [
        ("ray", "", ["--ray"], "--ray needs Ray: pip install 'prhea[ray]'"),
        (
            "stable_baselines3",
            "[[algos]]\nname = 'ppo'\nalgo = 'ppo'\nbudget = 2048\n",
            [],
            "the grid's ppo jobs (InvertedPendulum-v5/ppo/seed0) need Stable-Baselines3: pip "
            "install 'prhea[baselines]'",
        ),
    ],
)
def test_a_grid_that_needs_a_missing_extra_is_refused_before_anything_is_written(
    tmp_path, hidden, grid_text, extra, needle
):
    grid = tmp_path / "grid.toml"
    grid.write_text(
        "name = 'g'\ntasks = ['InvertedPendulum-v5']\nseeds = [0]\nepisodes = 1\nmax_steps = 2\n"
        + (grid_text or "[[algos]]\nname = 'r'\nalgo = 'rhea'\nhorizon = 2\ngenerations = 1\n")
    )
    out = tmp_path / "out"
    result = subprocess.run(
        [sys.executable, "-c", HIDDEN_EXTRAS_DRIVER, hidden, "experiment", str(grid), "--out",
         str(out), "--no-progress", *extra],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"prhea: error: {needle}"]
    assert not (out / "grid.json").exists()  # a later grid there is not refused for it


def test_a_grid_whose_only_job_failed_does_not_speak_of_others():
    from prhea.experiment import ExperimentError, _all_results
    from prhea.grid import jobs_of, load_grid

    jobs = jobs_of(load_grid(EXAMPLES / "tiny.toml"))
    with pytest.raises(ExperimentError) as one:
        _all_results(jobs[:1], {}, {jobs[0].key: "ValueError: x"})
    assert str(one.value) == f"1 of 1 job failed ({jobs[0].key}: ValueError: x)"
    with pytest.raises(ExperimentError) as three:
        _all_results(jobs[:3], {}, {jobs[0].key: "ValueError: x"})
    assert str(three.value).startswith("1 of 3 jobs failed, the others finished (")


def test_the_figures_label_close_budgets_apart_and_mark_unfinished_jobs(tmp_path, monkeypatch):
    # budgets of 119.25 and 120 steps per action read "119 119 120 120 ..." on the x axis;
    # an unfinished algorithm's place in scores.png was an empty slot, as if it scored 0
    from prhea import report

    def result(algo, sim_steps, kind="rhea"):
        episode = {"return": 10.0, "length": 4, "sim_steps": sim_steps}
        return {"task": "Hopper-v5", "algo": algo, "kind": kind, "horizon": 20,
                "generations": 20, "episodes": [episode], "max_steps": None}  # fmt: skip

    figures = {}
    monkeypatch.setattr(report, "save_png", lambda fig, out: figures.setdefault(out.name, fig))
    report.budget_figure([result("a", 477), result("b", 480)], tmp_path / "budget.png")
    ax = figures["budget.png"].axes[0]
    figures["budget.png"].canvas.draw()
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert labels and len(labels) == len(set(labels)), labels
    assert len(labels) <= 6, labels  # ten labels of "119.x" ran into each other
    pending = {**result("rhea-h50", 0), "horizon": 50, "generations": 50}
    report.scores([result("a", 477)], tmp_path / "scores.png", ["a", "rhea-h50"], [pending])
    ax = figures["scores.png"].axes[0]
    assert [t.get_text() for t in ax.texts] == ["not finished"]
    paper_mean = report._paper_score(report.PAPER["RHEA H=50"]["Hopper-v5"])[0]
    drawn = [line.get_ydata()[0] for line in ax.get_lines() if line.get_marker() == "D"]
    assert paper_mean in drawn  # the paper's number for the unfinished column is still drawn
