"""A grid's time left, read off its jobs' files.

Work is counted in seconds of raw MuJoCo on one core: simulator steps times the task's
measured cost per step (`JobCost`, `JobFiles`, `TimeLeft`). `prhea experiment` shows it in
its progress bar and `--status`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prhea.config import default_budget
from prhea.grid import ExperimentError, Job
from prhea.planner import candidates_per_cycle, population_size
from prhea.play import episode_limit


@dataclass(frozen=True)
class JobCost:
    """A job's work in simulator steps, known up front: its training budget, and the bound of
    one evaluation episode, at full length (limit x H x the candidates of a cycle: NG x NP,
    fewer for iCEM, `candidates_per_cycle`)."""

    training: int
    episode_bound: int
    episodes: int


@dataclass(frozen=True)
class JobFiles:
    """What a job's files show done: training steps, each finished evaluation episode's
    steps, and the wall seconds the job spent on them."""

    started: bool
    finished: bool
    trained: int
    played: tuple[int, ...]
    wall_s: float
    # the episode under way, as its partial file saved it: (steps, simulator steps, return)
    partial: tuple[int, int, float] | None = None


@functools.cache
def _task_facts(task: str) -> tuple[int, Any, float]:
    """(action dim, the env's spec, CPU seconds per env step of raw MuJoCo on one core)."""
    import mujoco

    from prhea.sim.mujoco import make_env

    env = make_env(task)
    try:
        model, data, skip = env.unwrapped.model, env.unwrapped.data, env.unwrapped.frame_skip
        best = math.inf
        for _ in range(3):  # CPU time, the fastest of three, so that a busy machine counts less
            env.reset(seed=0)
            started, steps = time.thread_time(), 0
            while time.thread_time() - started < 0.005:
                mujoco.mj_step(model, data, nstep=skip)
                steps += 1
            best = min(best, (time.thread_time() - started) / steps)
        return int(np.prod(env.action_space.shape)), env.spec, best
    finally:
        env.close()


def job_cost(job: Job) -> JobCost:
    """The simulator steps `job` will spend at most: its training budget (a run saved with
    another trains on to the grid's, `PRHEAKind.train`) and its episodes (a planner's: limit
    x H x its candidates per cycle; PPO's: one env step per step). PPO's training steps are
    weighed apart (`TimeLeft.ppo_step_work`): their network updates cost far more than the
    physics."""
    action_dim, spec, _ = _task_facts(job.task)
    limit = job.max_steps or episode_limit(None, spec)
    if job.algo.kind == "ppo":
        episode_bound = limit
    else:
        config = job.planner_config()
        candidates = candidates_per_cycle(config, action_dim)
        if job.algo.kind == "prhea" and config.knots is not None:
            # generation 1 also simulates the policy rollouts that the knots are fitted to
            candidates += population_size(config, action_dim) - 1
        episode_bound = limit * candidates * config.horizon
    return JobCost(job.budget, episode_bound, job.episodes)


def saved_budget(folder: Path) -> int | None:
    """The training budget a job's run saved (a resumed run keeps it), None before it has
    one."""
    path = folder / "train" / "config.json"
    if not path.exists():
        return None
    config = json.loads(path.read_text())["config"]
    return int(config["budget"]) or default_budget(config["env_id"])


def read_results(
    path: Path, keys: tuple[str, ...] = (), episode_keys: tuple[str, ...] = ("sim_steps",)
) -> dict[str, Any]:
    """A finished job's `results.json`, with `keys` and a list of episodes that each have
    `episode_keys`. One that cannot be read back (cut short, edited by hand) is an
    ExperimentError that says how to recover: without it, a rerun of the grid writes it
    again from the episodes' own files, playing only those that are missing."""
    remedy = f"delete it, and rerun the grid to write it again from {path.parent / 'episodes'}"
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ExperimentError(f"{path} is unreadable ({exc}); {remedy}") from None
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ExperimentError(f"{path} has no list of episodes; {remedy}")
    missing = [key for key in keys if key not in data]
    if missing:
        raise ExperimentError(f"{path} lacks {', '.join(missing)}; {remedy}")
    for i, episode in enumerate(data["episodes"]):
        if not isinstance(episode, dict) or any(key not in episode for key in episode_keys):
            raise ExperimentError(
                f"{path}: episode {i} lacks one of {', '.join(episode_keys)}; {remedy}"
            )
    return data


def read_job_files(folder: Path) -> JobFiles:
    """A job folder's progress; a folder that does not exist yet shows nothing done."""
    trained, training_s = training_progress(folder / "train")
    results = folder / "results.json"
    if results.exists():
        episodes = read_results(results)["episodes"]
    else:
        paths = sorted((folder / "episodes").glob("episode*.json"))
        episodes = [json.loads(path.read_text()) for path in paths]
    partial, partial_s = None if results.exists() else _partial_episode(folder), 0.0
    if partial is not None:
        partial, partial_s = partial
    if episodes or partial:  # evaluation starts once training is over, after its last row
        trained = max(trained, saved_budget(folder) or 0)
    return JobFiles(
        (folder / "train" / "config.json").exists()
        or bool(episodes)
        or partial is not None
        or results.exists(),
        results.exists(),
        trained,
        tuple(int(e["sim_steps"]) for e in episodes),
        training_s + sum(float(e.get("wall_s", 0.0)) for e in episodes) + partial_s,
        partial,
    )


def _partial_episode(folder: Path) -> tuple[tuple[int, int, float], float] | None:
    """((steps, simulator steps, return so far), wall seconds) of the episode that a job's
    partial file holds (a long evaluation episode saves one as it goes), or None."""
    paths = sorted((folder / "episodes").glob("episode*.partial.npz"))
    if not paths:
        return None
    try:
        with np.load(paths[-1], allow_pickle=False) as f:
            header = json.loads(f["header"].tobytes().decode())
            rewards = f["rewards"]
        progress = (len(rewards), int(header["sim_steps"]), float(rewards.sum()))
        return progress, float(header["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):  # being replaced, or cut short
        return None


def training_progress(run_dir: Path) -> tuple[int, float]:
    """(simulator steps, wall seconds) of a training run's last whole progress row; zeros
    before its first."""
    try:
        with open(run_dir / "progress.csv", "rb") as f:
            header = f.readline().decode(errors="replace").strip().split(",")
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4096))
            tail = f.read().decode(errors="replace")
    except OSError:
        return 0, 0.0
    if "sim_steps" not in header or "wall_s" not in header:
        return 0, 0.0
    steps_at, wall_at = header.index("sim_steps"), header.index("wall_s")
    for row in reversed(tail.split("\n")[:-1]):  # after the last newline: a row being written
        fields = row.split(",")
        try:
            return int(fields[steps_at]), float(fields[wall_at])
        except (ValueError, IndexError):  # the header, or a piece cut by the 4 KiB window
            continue
    return 0, 0.0


JobRow = tuple[Job, JobFiles, float]  # a job, its files, its unplayed episodes' expected steps

# Wall seconds per PPO training step before a grid's own PPO jobs record any: SB3's `learn`
# ran at 791 env steps/s on the Zoo's Hopper settings, one core (benchmarks/ppo_library.py).
PPO_STEP_SECONDS = 1 / 791
# a planner's job that has run this long counts its work left at its own pace (`work`)
OWN_PACE_AFTER_S = 600.0


class TimeLeft:
    """A grid's time left, from its jobs' files.

    Work is counted in seconds of raw MuJoCo on one core: simulator steps times the task's
    measured cost per step, so that a Humanoid step weighs more than a Swimmer step. An
    evaluation episode not yet played is expected to cost what the finished episodes of the
    same task and algorithm cost on average (Hopper's RHEA episodes end early). Before
    there are any, a planner's episode is expected to use the same share of its bound
    (`JobCost.episode_bound`, which counts iCEM's shrinking population, so that the share
    is what the task's falls leave) as the task's other planners' episodes, the largest
    such share (Humanoid's RHEA H=20 episodes fall within about 90 of their 1000 steps,
    and simulate 7% of their bound), else its full-length bound. The speed is the work the
    jobs' files record per second of their wall time, one job at a time; it is steadier
    than the rate of the last minutes, which moves in steps of whole training or evaluation
    episodes.
    The time left is the work left at that speed on each of `slots` workers, but no less
    than the largest job's work left on one, which is how a grid ends.

    PPO's training steps cost mostly network updates, not physics: each weighs the wall
    seconds a PPO training step has taken in this grid so far, converted into work at the
    planners' recorded speed (`ppo_step_work`)."""

    def __init__(self, jobs: list[Job], out: Path, grid_jobs: list[Job] | None = None) -> None:
        """The time left of `jobs`, where they are some of `grid_jobs` (`--only`): the
        others' files still give the speed and the expected cost of unplayed episodes."""
        self.jobs, self.out = jobs, out
        self.costs = {job.key: job_cost(job) for job in jobs}
        if grid_jobs is None:
            self.grid_jobs = jobs
        else:  # the others only inform: one whose planner cannot be built is left out
            for job in grid_jobs:
                if job.key not in self.costs:
                    with contextlib.suppress(Exception):
                        self.costs[job.key] = job_cost(job)
            self.grid_jobs = [job for job in grid_jobs if job.key in self.costs]
        self.step_seconds = {job.task: _task_facts(job.task)[2] for job in self.grid_jobs}
        self._finished: dict[str, JobFiles] = {}
        self._grid_rows: list[JobRow] = []  # every grid job's, as `jobs_files` last read them

    def files(self, job: Job) -> JobFiles:
        if job.key in self._finished:
            return self._finished[job.key]
        folder = self.out / job.key
        files = read_job_files(folder)
        if job.algo.kind == "prhea" and saved_budget(folder) not in (None, job.budget):
            # a rerun trains on to the grid's budget, then plays every episode again
            files = dataclasses.replace(files, finished=False, played=())
        elif files.finished and len(files.played) < job.episodes:
            files = dataclasses.replace(files, finished=False)  # a rerun plays the missing ones
        if files.finished:
            self._finished[job.key] = files
        return files

    def work(self, rows: list[JobRow] | None = None) -> tuple[float, dict[str, float]]:
        """(work done, each job's work left), in seconds of raw MuJoCo on one core, from
        `rows` (`jobs_files()`, read now if not given).

        A planner's job that has run for `OWN_PACE_AFTER_S` or more counts its work left at
        its own pace: the task's cost per step is measured on ordinary states, and some
        planners' states cost far more (Ant's RHEA H=50 rollouts, 50 steps of random
        actions, simulate at a third of the speed of its H=20 ones or less), which the
        grid's speed would not show until the job finished."""
        rows = rows if rows is not None else self.jobs_files()
        done_by_job, left = self._tally(rows)
        speed = self.recorded_speed(rows)
        for job, files, _ in rows:
            own = done_by_job[job.key]
            if (
                speed
                and self.costs[job.key].training == 0
                and files.wall_s >= OWN_PACE_AFTER_S
                and own > 0
            ):
                left[job.key] *= files.wall_s * speed / own
        return sum(done_by_job.values()), left

    def _tally(self, rows: list[JobRow]) -> tuple[dict[str, float], dict[str, float]]:
        """(each job's work done, each job's work left) at the tasks' costs per step, without
        `work`'s own-pace correction."""
        ppo = self.ppo_step_work(rows)
        done_by_job, left = {}, {}
        for job, files, per_episode in rows:
            cost, weight = self.costs[job.key], self.step_seconds[job.task]
            train_weight = ppo if job.algo.kind == "ppo" else weight
            trained = min(files.trained, cost.training)
            under_way = files.partial[1] if files.partial else 0  # the partial episode's steps
            done_by_job[job.key] = train_weight * trained + weight * (sum(files.played) + under_way)
            episodes_left = max(0, cost.episodes - len(files.played))
            playing = episodes_left * per_episode
            if under_way and episodes_left:
                # the episode under way: what is left of its expected cost, or, once it has
                # outlived that, of its bound (it may play to its time limit)
                expected = per_episode if under_way < per_episode else cost.episode_bound
                playing += max(0.0, expected - under_way) - per_episode
            left[job.key] = (
                0.0
                if files.finished
                else train_weight * (cost.training - trained) + weight * playing
            )
        return done_by_job, left

    def ppo_step_work(self, rows: list[JobRow]) -> float:
        """The work of one PPO training step: the wall seconds per step of the grid's PPO
        trainings so far (`PPO_STEP_SECONDS` before any), times the planners' recorded
        speed (work per wall second; 1 before they record any), so that a PPO job's time
        left reads at the grid's speed."""
        rows = self._everything(rows)
        ppo = [files for job, files, _ in rows if job.algo.kind == "ppo" and files.trained]
        steps, wall = sum(f.trained for f in ppo), sum(f.wall_s for f in ppo)
        per_step = wall / steps if steps and wall > 0 else PPO_STEP_SECONDS
        done = wall = 0.0
        for job, files, _ in rows:
            if job.algo.kind != "ppo":
                trained = min(files.trained, self.costs[job.key].training)
                under_way = files.partial[1] if files.partial else 0
                done += self.step_seconds[job.task] * (trained + sum(files.played) + under_way)
                wall += files.wall_s
        return per_step * (done / wall if done > 0 and wall > 0 else 1.0)

    def _everything(self, rows: list[JobRow]) -> list[JobRow]:
        """`rows` widened to every grid job's, where `rows` are the selected jobs'."""
        return self._grid_rows if self.grid_jobs is not self.jobs else rows

    def jobs_files(self) -> list[JobRow]:
        """Each job, its files, and the steps its unplayed episodes are expected to cost."""
        files = {job.key: self.files(job) for job in self.grid_jobs}
        played: dict[tuple[str, str], list[int]] = {}
        used: dict[tuple[str, str], list[float]] = {}  # planners': steps / their bound
        for job in self.grid_jobs:
            key, steps = (job.task, job.algo.name), files[job.key].played
            played.setdefault(key, []).extend(steps)
            if job.algo.kind != "ppo" and steps:
                bound = self.costs[job.key].episode_bound
                used.setdefault(key, []).extend(s / bound for s in steps)
        rows = []
        for job in self.grid_jobs:
            seen, bound = played[(job.task, job.algo.name)], self.costs[job.key].episode_bound
            others = [np.mean(f) for (task, _), f in used.items() if task == job.task]
            if seen:
                per_episode = float(np.mean(seen))
            elif job.algo.kind != "ppo" and others:  # as much of its bound as the most
                per_episode = bound * float(max(others))  # of the task's other planners
            else:
                per_episode = float(bound)
            rows.append((job, files[job.key], per_episode))
        self._grid_rows = rows
        selected = {job.key for job in self.jobs}
        return [row for row in rows if row[0].key in selected]

    def recorded_speed(self, rows: list[JobRow] | None = None) -> float | None:
        """Work per wall second of one job, over all the work the files record."""
        rows = self._everything(rows if rows is not None else self.jobs_files())
        done = sum(self._tally(rows)[0].values())
        wall = sum(files.wall_s for _, files, _ in rows)
        return done / wall if wall > 0 else None

    def seconds(self, slots: int) -> float:
        """The estimated time left on `slots` workers; NaN before the files record any work."""
        rows = self.jobs_files()
        _, left = self.work(rows)
        speed = self.recorded_speed(rows)
        return time_left_at(left, speed * slots if speed else math.nan, slots)


def time_left_at(left: dict[str, float], rate: float, slots: int) -> float:
    """Seconds to do each job's work `left` at `rate` (work per second, over `slots`
    workers): no less than the largest job on one worker, which is how a grid ends."""
    if not any(left.values()):
        return 0.0
    if not rate > 0:
        return math.nan
    return max(sum(left.values()) / rate, max(left.values()) * slots / rate)


def duration_text(seconds: float) -> str:
    """A time as a person reads it: 40 s, 25 min, 3 h 05 min, 12 days; "?" for NaN."""
    if not math.isfinite(seconds):
        return "?"
    seconds = max(seconds, 0.0)
    if seconds >= 100 * 3600:
        days = seconds / 86400
        return f"{days:.0f} days" if days < 3650 else f"{days / 365.25:.2g} years"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    hours, minutes = divmod(round(seconds / 60), 60)
    return f"{hours} h {minutes:02d} min"
