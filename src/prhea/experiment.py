"""Experiment grids: tasks x algorithms x seeds, each job trains (p-RHEA) and/or plays.

A grid comes from a TOML file (see `examples/`). Every job writes its own directory under
the experiment directory: `train/` (a training run, for p-RHEA) and `results.json` (the
real-play episodes). A job with `results.json` is finished and is skipped on a rerun; an
interrupted training run is resumed (`prhea.train`), and an interrupted job replays only
its unfinished episodes. Jobs run in a local process pool (or on Ray), the most work first,
with the machine's cores split between the concurrent jobs. `TimeLeft` reads the time left
off the jobs' files; Ctrl-C or SIGTERM stops the grid and its running jobs cleanly.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import multiprocessing
import os
import signal
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prhea.config import default_budget
from prhea.files import atomic_write_bytes
from prhea.optim.cmaes import paper_population_size
from prhea.sim.mujoco import default_threads
from prhea.stopping import STOP_SIGNALS, handling


class ExperimentError(ValueError):
    """A grid file that cannot be run; the message says what is wrong."""


class JobInterruptedError(RuntimeError):
    """A job's training was stopped (signal) before its budget; a rerun resumes it."""


@dataclass(frozen=True)
class Algo:
    """One column of the paper's tables: RHEA with a horizon, or p-RHEA (trained first)."""

    name: str
    kind: str  # "rhea" or "prhea"
    horizon: int = 20
    generations: int = 20
    budget: dict[str, int] = field(default_factory=dict)
    """p-RHEA training budget per task id; a task not listed gets the paper's."""


@dataclass(frozen=True)
class Grid:
    name: str
    tasks: tuple[str, ...]
    algos: tuple[Algo, ...]
    seeds: tuple[int, ...]
    episodes: int
    max_steps: int | None = None


@dataclass(frozen=True)
class Job:
    task: str
    algo: Algo
    seed: int
    episodes: int
    max_steps: int | None

    @property
    def key(self) -> str:
        return f"{self.task}/{self.algo.name}/seed{self.seed}"


def load_grid(path: Path) -> Grid:
    """Parse a grid file; every defect is an `ExperimentError` naming the file."""
    try:
        raw = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ExperimentError(f"cannot read grid {path}: {exc}") from None
    try:
        algos = tuple(
            Algo(
                name=str(a["name"]),
                kind=str(a["algo"]),
                horizon=int(a.get("horizon", 20)),
                generations=int(a.get("generations", 5 if a["algo"] == "prhea" else 20)),
                budget={str(k): int(v) for k, v in a.get("budget", {}).items()},
            )
            for a in raw["algos"]
        )
        grid = Grid(
            name=str(raw.get("name", Path(path).stem)),
            tasks=tuple(str(t) for t in raw["tasks"]),
            algos=algos,
            seeds=tuple(int(s) for s in raw["seeds"]),
            episodes=int(raw.get("episodes", 10)),
            max_steps=int(raw["max_steps"]) if "max_steps" in raw else None,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ExperimentError(f"grid {path} is malformed ({type(exc).__name__}: {exc})") from None
    for kind, names in (
        ("task", grid.tasks),
        ("algo name", [a.name for a in grid.algos]),
        ("seed", grid.seeds),
    ):
        repeated = sorted({str(n) for n in names if names.count(n) > 1})
        if repeated:  # two jobs would share one directory
            raise ExperimentError(f"grid {path}: {kind} listed twice: {', '.join(repeated)}")
    for algo in grid.algos:
        if algo.kind not in ("rhea", "prhea"):
            raise ExperimentError(f"grid {path}: algo {algo.name!r} must be rhea or prhea")
        if algo.horizon < 1 or algo.generations < 1:
            raise ExperimentError(
                f"grid {path}: algo {algo.name!r} needs horizon, generations >= 1"
            )
    if not grid.tasks or not grid.algos or not grid.seeds or grid.episodes < 1:
        raise ExperimentError(f"grid {path} needs tasks, algos, seeds and episodes >= 1")
    return grid


def jobs_of(grid: Grid) -> list[Job]:
    return [
        Job(task, algo, seed, grid.episodes, grid.max_steps)
        for task in grid.tasks
        for algo in grid.algos
        for seed in grid.seeds
    ]


@dataclass(frozen=True)
class JobCost:
    """A job's work in simulator steps, known up front: its training budget, and the bound of
    one evaluation episode, at full length (limit x NG x NP x H)."""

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


def _episode_limit(job: Job, spec: Any) -> int:
    """The steps an evaluation episode of `job` may last (`spec`: the env's)."""
    return job.max_steps or (spec.max_episode_steps if spec else None) or 1000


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


def job_cost(job: Job, folder: Path | None = None) -> JobCost:
    """The simulator steps `job` will spend at most: its training budget (the one saved in
    `folder`'s training run once there is one, which a resumed run keeps) and its episodes."""
    action_dim, spec, _ = _task_facts(job.task)
    population = paper_population_size(job.algo.horizon * action_dim)
    episode_bound = _episode_limit(job, spec) * job.algo.generations * population
    training = 0
    if job.algo.kind == "prhea":
        saved = saved_budget(folder) if folder is not None else None
        training = saved or job.algo.budget.get(job.task, 0) or default_budget(job.task)
    return JobCost(training, episode_bound * job.algo.horizon, job.episodes)


def saved_budget(folder: Path) -> int | None:
    """The training budget a job's run saved (a resumed run keeps it), None before it has
    one."""
    path = folder / "train" / "config.json"
    if not path.exists():
        return None
    config = json.loads(path.read_text())["config"]
    return int(config["budget"]) or default_budget(config["env_id"])


def read_job_files(folder: Path) -> JobFiles:
    """A job folder's progress; a folder that does not exist yet shows nothing done."""
    trained, training_s = training_progress(folder / "train")
    results = folder / "results.json"
    if results.exists():
        episodes = json.loads(results.read_text())["episodes"]
    else:
        paths = sorted((folder / "episodes").glob("episode*.json"))
        episodes = [json.loads(path.read_text()) for path in paths]
    if episodes:  # evaluation starts once training is over, after its last progress row
        trained = max(trained, saved_budget(folder) or 0)
    return JobFiles(
        (folder / "train" / "config.json").exists() or bool(episodes) or results.exists(),
        results.exists(),
        trained,
        tuple(int(e["sim_steps"]) for e in episodes),
        training_s + sum(float(e.get("wall_s", 0.0)) for e in episodes),
    )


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


class TimeLeft:
    """A grid's time left, from its jobs' files.

    Work is counted in seconds of raw MuJoCo on one core: simulator steps times the task's
    measured cost per step, so that a Humanoid step weighs more than a Swimmer step. An
    evaluation episode not yet played is expected to cost what the finished episodes of the
    same task and algorithm cost on average (Hopper's RHEA episodes end early), else its
    full-length bound. The speed is the work the jobs' files record per second of their wall
    time, one job at a time; it is steadier than the rate of the last minutes, which moves in
    steps of whole training or evaluation episodes. The time left is the work left at that
    speed on each of `slots` workers, but no less than the largest job's work left on one,
    which is how a grid ends."""

    def __init__(self, jobs: list[Job], out: Path) -> None:
        self.jobs, self.out = jobs, out
        self.costs = {job.key: job_cost(job, out / job.key) for job in jobs}
        self.step_seconds = {job.task: _task_facts(job.task)[2] for job in jobs}
        self._finished: dict[str, JobFiles] = {}

    def files(self, job: Job) -> JobFiles:
        if job.key in self._finished:
            return self._finished[job.key]
        files = read_job_files(self.out / job.key)
        if files.finished:
            self._finished[job.key] = files
        return files

    def work(self, rows: list[JobRow] | None = None) -> tuple[float, dict[str, float]]:
        """(work done, each job's work left), in seconds of raw MuJoCo on one core, from
        `rows` (`jobs_files()`, read now if not given)."""
        done, left = 0.0, {}
        for job, files, per_episode in rows if rows is not None else self.jobs_files():
            cost, weight = self.costs[job.key], self.step_seconds[job.task]
            trained = min(files.trained, cost.training)
            done += weight * (trained + sum(files.played))
            episodes_left = max(0, cost.episodes - len(files.played))
            left[job.key] = (
                0.0
                if files.finished
                else weight * (cost.training - trained + episodes_left * per_episode)
            )
        return done, left

    def jobs_files(self) -> list[JobRow]:
        """Each job, its files, and the steps its unplayed episodes are expected to cost."""
        files = {job.key: self.files(job) for job in self.jobs}
        played: dict[tuple[str, str], list[int]] = {}
        for job in self.jobs:
            played.setdefault((job.task, job.algo.name), []).extend(files[job.key].played)
        rows = []
        for job in self.jobs:
            seen = played[(job.task, job.algo.name)]
            per_episode = float(np.mean(seen)) if seen else self.costs[job.key].episode_bound
            rows.append((job, files[job.key], per_episode))
        return rows

    def recorded_speed(self, rows: list[JobRow] | None = None) -> float | None:
        """Work per wall second of one job, over all the work the files record."""
        rows = rows if rows is not None else self.jobs_files()
        done, _ = self.work(rows)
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
    """A time as a person reads it: 40 s, 25 min, 3 h 05 min; "?" for NaN."""
    if not math.isfinite(seconds):
        return "?"
    seconds = max(seconds, 0.0)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    hours, minutes = divmod(round(seconds / 60), 60)
    return f"{hours} h {minutes:02d} min"


def grid_status(grid: Grid, out: Path, workers: int | None = None) -> list[str]:
    """Where a grid stands, as lines for a person: each job's training steps and episodes,
    and the time left at the speed the jobs' files record (per job, as they ran)."""
    jobs = jobs_of(grid)
    workers = max(1, min(workers or default_threads(), len(jobs)))
    time_left = TimeLeft(jobs, out)
    rows = time_left.jobs_files()  # read once, so that all the lines agree
    _, left = time_left.work(rows)
    speed = time_left.recorded_speed(rows)
    width = max(len(job.key) for job in jobs)
    lines, finished = [], 0
    for job, files, _ in rows:
        finished += files.finished
        cost = time_left.costs[job.key]
        parts = ["finished" if files.finished else "started" if files.started else "not started"]
        if cost.training:
            trained = min(files.trained, cost.training)
            parts.append(f"training {trained / 1e6:.3g}M/{cost.training / 1e6:.3g}M steps")
        parts.append(f"episodes {len(files.played)}/{cost.episodes}")
        if not files.finished and speed:
            parts.append(f"left about {duration_text(left[job.key] / speed)}")
        lines.append(f"{job.key:<{width}}  " + ", ".join(parts))
    summary = f"{finished} of {len(jobs)} jobs finished"
    if speed and finished < len(jobs):
        alone = sum(left.values()) / speed
        together = time_left_at(left, speed * workers, workers)
        summary += (
            f"; work left about {duration_text(alone)} on one worker at the speed recorded "
            f"so far, about {duration_text(together)} with {workers} such workers"
        )
    return [*lines, summary]


def run_job(job: Job, out: Path, threads: int) -> dict[str, Any]:
    """Train (p-RHEA) and play one job in `out`; returns and writes `results.json`."""
    from prhea.checkpoint import load_params
    from prhea.config import PlannerConfig
    from prhea.planner import Planner
    from prhea.play import play_episode, save_trajectory
    from prhea.prior import LearnedPrior
    from prhea.sim import make_env, make_forward_model
    from prhea.train import TrainConfig, Trainer

    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "train"
    if job.algo.kind == "prhea":
        if (run_dir / "checkpoint.npz").exists():
            trainer = Trainer.resume(run_dir, threads)
        else:
            budget = job.algo.budget.get(job.task, 0)
            config = TrainConfig(env_id=job.task, seed=job.seed, budget=budget)
            trainer = Trainer.create(config, run_dir, threads)
        counters = trainer.run()
        if counters.sim_steps < trainer.config.total_budget:
            raise JobInterruptedError(f"{job.key}: training stopped; rerun to resume it")
    env = make_env(job.task)
    model = make_forward_model(env, threads)
    params = None
    if job.algo.kind == "prhea":
        params = load_params(run_dir, job.task, model.obs_dim, model.action_dim)
    config = PlannerConfig(horizon=job.algo.horizon, generations=job.algo.generations)
    limit = _episode_limit(job, env.spec)
    episodes = []
    for i in range(job.episodes):
        # An episode is final once its summary is written (after its trajectory), so an
        # interrupted job replays only the episodes it had not finished.
        summary = out / "episodes" / f"episode{i}.json"
        if summary.exists():
            episodes.append(json.loads(summary.read_text()))
            continue
        # evaluation episodes of different training seeds use different env seeds
        seed = 10_000 * (job.seed + 1) + i
        rng = np.random.default_rng(seed)
        prior = LearnedPrior(params, rng) if params is not None else None
        episode = play_episode(env, Planner(model, config, rng, prior), seed, limit)
        episodes.append(episode.summary())
        save_trajectory(out / "episodes" / f"episode{i}.npz", job.task, episode)
        atomic_write_bytes(summary, json.dumps(episodes[-1]).encode())
    model.close()
    scores = np.array([e["return"] for e in episodes])
    result = {
        "task": job.task,
        "algo": job.algo.name,
        "kind": job.algo.kind,
        "seed": job.seed,
        "horizon": job.algo.horizon,
        "generations": job.algo.generations,
        "max_steps": job.max_steps,
        "episodes": episodes,
        "mean": float(scores.mean()),
        "std": float(scores.std()),
        "wall_s": round(time.perf_counter() - started, 2),
    }
    atomic_write_bytes(out / "results.json", json.dumps(result, indent=1).encode())
    return result


PROGRESS_EVERY_S = 10.0  # how often a running grid's progress is refreshed
STOP_FILE = ".stop"  # written into the experiment directory when the grid is interrupted


def _ignore_stop_signals() -> None:
    """A pool worker's initializer: between jobs it ignores SIGINT and SIGTERM. A worker
    killed while it waits for a job would die holding the pool's queue lock, and the
    others, and the grid's shutdown, would wait for it forever."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def _run_job_in_worker(job: Job, out: str, experiment: str, threads: int) -> dict[str, Any]:
    # a job the pool had queued before an interrupt must not start
    if (Path(experiment) / STOP_FILE).exists():
        raise JobInterruptedError(f"{job.key}: not started, the grid was interrupted")
    # During the job a stop signal interrupts it (a training's own handler checkpoints first)
    with handling(signal.default_int_handler):
        return run_job(job, Path(out), threads)


def _read_tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _write_tree(folder: Path, files: dict[str, bytes]) -> None:
    for name, payload in files.items():
        atomic_write_bytes(folder / name, payload)


def _run_job_portable(
    job: Job, files: dict[str, bytes], threads: int
) -> tuple[dict[str, Any], dict[str, bytes]]:
    """`run_job` in a private folder of whichever machine runs it. The job's files travel
    both ways by value, so the experiment directory need not be on shared storage."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="prhea-job-") as folder:
        _write_tree(Path(folder), files)
        result = run_job(job, Path(folder), threads)
        return result, _read_tree(Path(folder))


def run_experiment(
    grid: Grid,
    out: Path,
    workers: int | None = None,
    progress: Callable[[int, int, int, float], None] | None = None,
    ray_address: str | None = None,
) -> list[dict[str, Any]]:
    """Run every unfinished job of `grid` under `out`, `workers` at a time.

    With `ray_address` ("local" for a Ray started here), the jobs are Ray tasks of
    `threads` CPUs each. The unfinished jobs start in order of their estimated work left,
    the largest first, so that the grid does not end with one long job running alone.
    `progress(done, running, total, seconds_left)` is called as jobs start and finish, and
    every `PROGRESS_EVERY_S` between (`TimeLeft` estimates the time left)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "grid.json", json.dumps(asdict(grid), indent=1).encode())
    jobs = jobs_of(grid)
    cores = default_threads()
    workers = max(1, min(workers or cores, len(jobs)))
    threads = max(1, cores // workers)
    results: dict[str, dict[str, Any]] = {}
    pending = []
    for job in jobs:
        path = out / job.key / "results.json"
        if path.exists():
            results[job.key] = json.loads(path.read_text())
        else:
            pending.append(job)
    try:
        time_left: TimeLeft | None = TimeLeft(jobs, out)
        left_at_start = time_left.work()[1]
        pending.sort(key=lambda j: left_at_start[j.key], reverse=True)
    except Exception:  # a job file it cannot read: the jobs say so themselves, in grid order
        time_left = None

    def report(running: int, slots: int) -> None:
        if progress is None:
            return
        seconds = math.nan
        with contextlib.suppress(Exception):  # a file read mid-write must not stop a grid
            seconds = time_left.seconds(slots) if time_left is not None else math.nan
        progress(len(results), running, len(jobs), seconds)

    report(0, workers)
    if ray_address is not None:
        with _sigterm_interrupts():  # so that a SIGTERM still shuts Ray down
            for job, result in _run_on_ray(pending, out, threads, ray_address, report):
                results[job.key] = result
        report(0, workers)
        return [results[job.key] for job in jobs]
    # spawn, not fork: the parent may hold MuJoCo or JAX threads
    context = multiprocessing.get_context("spawn")
    stop_file = out / STOP_FILE
    stop_file.unlink(missing_ok=True)
    try:
        with (
            _sigterm_interrupts(),
            ProcessPoolExecutor(
                max_workers=workers, mp_context=context, initializer=_ignore_stop_signals
            ) as pool,
        ):
            try:
                futures = {
                    pool.submit(_run_job_in_worker, job, str(out / job.key), str(out), threads): job
                    for job in pending
                }
                remaining = set(futures)
                while remaining:
                    report(min(workers, len(remaining)), workers)
                    done, remaining = wait(
                        remaining, timeout=PROGRESS_EVERY_S, return_when=FIRST_COMPLETED
                    )
                    for future in done:
                        results[futures[future].key] = future.result()
            except BaseException:
                _stop_pool(pool, stop_file)
                raise
    finally:
        stop_file.unlink(missing_ok=True)
    report(0, workers)
    return [results[job.key] for job in jobs]


def _stop_pool(pool: ProcessPoolExecutor, stop_file: Path) -> None:
    """Stop a grid's pool after an interrupt or a job's error. Jobs not yet started must not
    start, which the stop file tells the workers; the running ones get SIGTERM (Ctrl-C in a
    terminal reaches them already, a SIGTERM to the grid does not): trainings checkpoint
    and stop, and an evaluation loses only its unfinished episode. That takes seconds, so
    further signals are ignored meanwhile rather than cut it short."""
    stop_file.touch()
    with handling(signal.SIG_IGN):
        # the pool's own worker processes (CPython keeps them in `_processes`); idle ones
        # ignore the signal
        for process in list(getattr(pool, "_processes", {}).values()):
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGTERM)
        pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """While active, SIGTERM (a batch system's stop, `kill`) interrupts like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    with handling(interrupt, (signal.SIGTERM,)):
        yield


def _run_on_ray(
    jobs: list[Job], out: Path, threads: int, address: str, report: Callable[[int, int], None]
):
    """Yield (job, result) as Ray tasks finish; each task's files are written under `out`.
    A Ray task's files come back only when it finishes, so the work left counts whole jobs."""
    try:
        import ray
    except ImportError:
        raise ExperimentError("--ray needs Ray: pip install 'prhea[ray]'") from None
    if address == "local":
        ray.init(num_cpus=default_threads(), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=threads)(_run_job_portable)
        refs = {}
        for job in jobs:
            folder = out / job.key
            files = _read_tree(folder) if folder.exists() else {}
            refs[task.remote(job, files, threads)] = job
        remaining = list(refs)
        try:
            slots = max(1, int(ray.cluster_resources().get("CPU", threads)) // threads)
        except Exception:  # only the progress display needs it
            slots = 1
        try:
            while remaining:
                report(min(len(remaining), slots), slots)
                done, remaining = ray.wait(remaining, num_returns=1, timeout=PROGRESS_EVERY_S)
                if not done:
                    continue
                job = refs[done[0]]
                result, files = ray.get(done[0])
                _write_tree(out / job.key, files)
                yield job, result
        except BaseException:  # on a cluster, tasks outlive the driver unless cancelled
            for ref in remaining:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        ray.shutdown()
