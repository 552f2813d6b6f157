"""Running a grid (`prhea.grid`): its jobs in a local process pool or on Ray.

Every job writes its own directory under the experiment directory: `job.json` (its
settings), `train/` (a training run, for p-RHEA and PPO), `episodes/` and `results.json`
(the real-play episodes). A job with `results.json` is finished and is skipped on a rerun;
an interrupted training run is resumed (`prhea.train`), and an interrupted job replays only
its unfinished episodes, a long episode from where it stopped. A rerun of an edited grid is
checked against each job's `job.json`: a job whose settings changed is refused (or, with
`force`, deleted and run again, or only played again where only its evaluation changed); a
job given more episodes plays the missing ones (one given fewer keeps its first ones), a
p-RHEA job given another budget, no less than it has trained, trains on to it, and a job
that has played no episode yet may change its `episode_seed`. Jobs run the most work
first, with the machine's cores split between the concurrent jobs, and one `prhea
experiment` at a time holds an experiment directory.
`prhea.timeleft` reads the time left off the jobs' files; Ctrl-C or SIGTERM stops the grid
and its running jobs cleanly.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import math
import multiprocessing
import os
import re
import shutil
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from prhea import clock
from prhea.config import PlannerSettingsError
from prhea.files import atomic_write_bytes, directory_kind
from prhea.grid import (
    EPISODE_SEED_STRIDE,
    Algo,
    ExperimentError,
    Grid,
    Job,
    jobs_of,
    load_grid,
)
from prhea.jobs import KINDS, JobInterruptedError
from prhea.locks import LOCK_FILE, locked
from prhea.play import save_trajectory
from prhea.sim.mujoco import default_threads
from prhea.stopping import STOP_SIGNALS, handling
from prhea.timeleft import (
    JobCost,
    JobFiles,
    TimeLeft,
    duration_text,
    job_cost,
    read_job_files,
    read_results,
    saved_budget,
    time_left_at,
    training_progress,
)

__all__ = [
    "Algo",
    "ExperimentError",
    "Grid",
    "Job",
    "JobCost",
    "JobFiles",
    "JobInterruptedError",
    "TimeLeft",
    "changed_jobs",
    "duration_text",
    "grid_status",
    "job_cost",
    "jobs_of",
    "load_grid",
    "read_job_files",
    "run_experiment",
    "run_job",
    "saved_budget",
    "time_left_at",
    "training_progress",
]

JOB_FILE = "job.json"


def changed_jobs(jobs: list[Job], out: Path) -> dict[str, list[str]]:
    """The jobs under `out` whose directory holds results of other settings than the
    grid's now: job key -> what changed ("horizon 20 -> 50"). More episodes than before is
    no change: the job plays the missing ones. A directory from before `job.json` existed
    is checked against what its results and training config record, and adopted."""
    changed = {}
    for job in jobs:
        folder = out / job.key
        if not folder.exists():
            continue
        saved, complete = _saved_settings(folder)
        wanted = job.settings()
        diffs = []
        for key in sorted(set(saved) | set(wanted)):
            old, new = saved.get(key, SETTING_DEFAULTS.get(key)), wanted.get(key)
            if old == new or (key not in saved and not complete):
                continue
            if key == "episodes" and isinstance(old, int):
                continue  # more: it plays the missing ones; fewer: it keeps the first ones
            if key == "budget" and _trains_on(job, folder):
                continue
            if key == "episode_seed":
                old, new = (_first_env_seed(v, job.seed) for v in (old, new))
                if old == new or not _played_any(folder):
                    continue  # the default given as a number, or nothing played yet
            if key == "env_files" and key not in saved:
                continue  # a job.json from before it recorded them: the files are taken as they are
            if key == "env_files":
                edited = sorted(k for k in {*old, *new} if old.get(k) != new.get(k))
                diffs.append(f"the file {', '.join(edited)} names was edited since the job ran")
                continue
            diffs.append(f"{key} {_short(old)} -> {_short(new)}")
        if diffs:
            changed[job.key] = diffs
    return changed


def _first_env_seed(episode_seed: int | None, seed: int) -> int:
    """The env seed of a job's evaluation episode 0 (`Job.env_seed`): None is the default."""
    return EPISODE_SEED_STRIDE * (seed + 1) if episode_seed is None else int(episode_seed)


def _trains_on(job: Job, folder: Path) -> bool:
    """Whether a p-RHEA job's training can go on (or stop) at the job's budget, another than
    it ran with: it has not simulated more steps than that yet. Its run resumes to the new
    budget, as a run made with it from the start would be, and the networks it ends with
    play the episodes again (`_open_jobs`)."""
    if job.algo.kind != "prhea":
        return False
    trained, _ = training_progress(folder / "train")
    return trained <= job.budget


def _played_any(folder: Path) -> bool:
    """Whether a job has played (or begun) an evaluation episode."""
    episodes = folder / "episodes"
    return (folder / "results.json").exists() or (episodes.is_dir() and any(episodes.iterdir()))


# Settings that decide only a job's evaluation episodes, not its training (p-RHEA trains
# with its `train` table's H and NG, whatever it plays with)
PLAY_ONLY = {"episode_seed", "episodes", "max_steps", "horizon", "generations"}


def _replays_only(job: Job, folder: Path, diffs: list[str]) -> bool:
    """Whether `--force` on a changed job need only play its episodes again: its training
    is done or under way and every change is to the evaluation."""
    keys = {diff.split(" ", 1)[0] for diff in diffs}
    return job.algo.kind != "rhea" and (folder / "train").is_dir() and keys <= PLAY_ONLY


def _short(value: Any) -> str:
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else str(value)


# Settings that job.json files written before they existed leave out, at their value then
SETTING_DEFAULTS: dict[str, Any] = {"env_kwargs": {}, "episode_seed": None}


def _saved_settings(folder: Path) -> tuple[dict[str, Any], bool]:
    """What a job directory says it ran with, and whether that is all its settings:
    `job.json` (complete), or for an older directory what `results.json` and
    `train/config.json` record (only the keys they hold can be checked)."""
    path = folder / JOB_FILE
    if path.exists():
        return _read_json(path, dict), True
    saved: dict[str, Any] = {}
    results = folder / "results.json"
    if results.exists():
        data = _read_json(results, dict)
        for key in ("kind", "horizon", "generations", "max_steps", "seed"):
            if key in data:
                saved[key] = data[key]
        saved["episodes"] = len(data.get("episodes", []))
    config_path = folder / "train" / "config.json"
    if config_path.exists():
        config = _read_json(config_path, dict).get("config")
        if not isinstance(config, dict):
            raise ExperimentError(f"{config_path} holds no training config; delete {folder}")
        saved["seed"] = config.get("seed")
        budget = saved_budget(folder)
        if budget is not None:
            saved["budget"] = budget
        saved["env_kwargs"] = config.get("env_kwargs", {})
    return saved, False


def _read_json(path: Path, kind: type) -> Any:
    """A job file's JSON, which must be a `kind`; anything else is an ExperimentError."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ExperimentError(f"{path} is unreadable ({exc}); delete {path.parent}") from None
    if not isinstance(data, kind):
        raise ExperimentError(f"{path} is not a JSON {kind.__name__}; delete {path.parent}")
    return data


def _open_jobs(jobs: list[Job], out: Path, force: bool) -> None:
    """Check every existing job directory against the grid before anything runs."""
    changed = changed_jobs(jobs, out)
    if changed and not force:
        listed = "; ".join(f"{key}: {', '.join(d)}" for key, d in changed.items())
        raise ExperimentError(
            f"{len(changed)} job(s) in {out} ran with other settings than the grid's now "
            f"({listed}); rerun with --force to delete and rerun them, or use another --out"
        )
    for job in jobs:
        folder = out / job.key
        if job.key in changed and _replays_only(job, folder, changed[job.key]):
            (folder / "results.json").unlink(missing_ok=True)  # the training stays
            shutil.rmtree(folder / "episodes", ignore_errors=True)
            atomic_write_bytes(folder / JOB_FILE, json.dumps(job.settings(), indent=1).encode())
        elif job.key in changed:
            shutil.rmtree(folder)
        elif folder.exists():
            results = folder / "results.json"
            if results.exists() and len(read_results(results)["episodes"]) != job.episodes:
                # more episodes asked for: the job plays the missing ones; fewer: its results
                # are written again from the first ones' files
                results.unlink()
            trained_for = saved_budget(folder)
            if job.algo.kind == "prhea" and trained_for not in (None, job.budget):
                # another budget: the training goes on to it, and the networks it ends with
                # play the episodes again
                results.unlink(missing_ok=True)
                shutil.rmtree(folder / "episodes", ignore_errors=True)
            atomic_write_bytes(folder / JOB_FILE, json.dumps(job.settings(), indent=1).encode())


def _steps_text(steps: int) -> str:
    """Simulator steps as a person reads them: 20,000, then 1.5M."""
    return f"{steps:,}" if steps < 100_000 else f"{steps / 1e6:.3g}M"


def grid_status(
    grid: Grid,
    out: Path,
    workers: int | None = None,
    only: tuple[str, ...] = (),
    cores: int | None = None,
) -> list[str]:
    """Where a grid stands, as lines for a person: each job's training steps and episodes,
    and the time left at the speed the jobs' files record (per job, as they ran); `only`
    selects jobs as `run_experiment`'s does."""
    every = jobs_of(grid)
    jobs = select_jobs(every, only)
    workers = max(1, min(workers or cores or default_threads(), len(jobs)))
    time_left = TimeLeft(jobs, out, every)
    rows = time_left.jobs_files()  # read once, so that all the lines agree
    _, left = time_left.work(rows)
    speed = time_left.recorded_speed(rows)
    # before any job records its speed: raw MuJoCo's on one core, a rough guess (planning
    # and learning fall short of that speed; episodes that end early take less)
    recorded, speed = speed is not None, speed or 1.0
    about = "about" if recorded else "roughly"
    changed = changed_jobs(jobs, out)
    width = max(len(job.key) for job in jobs)
    lines, finished = [], 0
    for job, files, _ in rows:
        if job.key in changed:
            lines.append(
                f"{job.key:<{width}}  ran with other settings ({', '.join(changed[job.key])}): "
                "a run refuses it without --force"
            )
            continue
        finished += files.finished
        cost = time_left.costs[job.key]
        parts = ["finished" if files.finished else "started" if files.started else "not started"]
        if cost.training:
            trained = min(files.trained, cost.training)
            parts.append(f"training {_steps_text(trained)}/{_steps_text(cost.training)} steps")
        # a job given fewer episodes keeps its first ones
        parts.append(f"episodes {min(len(files.played), cost.episodes)}/{cost.episodes}")
        if files.partial is not None and not files.finished:
            steps, _, so_far = files.partial
            parts.append(f"episode {len(files.played) + 1} at step {steps} ({so_far:.1f} so far)")
        if not files.finished:
            parts.append(f"left {about} {duration_text(left[job.key] / speed)}")
        lines.append(f"{job.key:<{width}}  " + ", ".join(parts))
    summary = f"{finished} of {len(jobs)} job{'s' * (len(jobs) != 1)} finished"
    if finished < len(jobs):
        alone = sum(left.values()) / speed
        pace = " at the speed recorded so far" if recorded else ""
        summary += f"; work left {about} {duration_text(alone)} on one worker{pace}"
        if workers > 1:
            together = time_left_at(left, speed * workers, workers)
            summary += f", {about} {duration_text(together)} with {workers} such workers"
        if not recorded:
            summary += (
                " (at raw MuJoCo's speed with every episode at full length: no job has "
                "recorded a speed yet)"
            )
    return [*lines, summary]


def run_job(job: Job, out: Path, threads: int) -> dict[str, Any]:
    """Train (p-RHEA, PPO) and play one job in `out`, holding its lock; returns and writes
    `results.json`. The job's settings are written first (`job.json`), so that a rerun of an
    edited grid can tell a changed job from a finished one."""
    with locked(out, "job"):
        return _run_job_locked(job, out, threads)


def _run_job_locked(job: Job, out: Path, threads: int) -> dict[str, Any]:
    started = clock.running()
    atomic_write_bytes(out / JOB_FILE, json.dumps(job.settings(), indent=1).encode())
    kind = KINDS[job.algo.kind]
    kind.train(job, out, threads)
    agent = kind.agent(job, out, threads)
    episodes = []
    try:
        limit = job.max_steps or agent.episode_limit
        for i in range(job.episodes):
            # An episode is final once its summary is written (after its trajectory), so an
            # interrupted job replays only the episodes it had not finished; a long one
            # goes on from its partial file.
            summary = out / "episodes" / f"episode{i}.json"
            if summary.exists():
                episodes.append(json.loads(summary.read_text()))
                continue
            seed = job.env_seed(i)
            if hasattr(agent, "play_resumable"):
                partial = out / "episodes" / f"episode{i}.partial.npz"
                partial.parent.mkdir(parents=True, exist_ok=True)
                episode = agent.play_resumable(partial, seed, limit)
            else:
                episode = agent.play(seed, limit)
            episodes.append({**episode.summary(), "threads": threads})  # its wall time's
            save_trajectory(out / "episodes" / f"episode{i}.npz", job.task, episode, job.env_kwargs)
            atomic_write_bytes(summary, json.dumps(episodes[-1]).encode())
    finally:
        agent.close()
    scores = np.array([e["return"] for e in episodes])
    result = {
        **{k: v for k, v in job.settings().items() if k not in ("algo", "episodes")},
        "algo": job.algo.name,
        "episodes": episodes,
        "mean": float(scores.mean()),
        "std": float(scores.std()),
        "wall_s": round(clock.running() - started, 2),
    }
    atomic_write_bytes(out / "results.json", json.dumps(result, indent=1).encode())
    return result


PROGRESS_EVERY_S = 10.0  # how often a running grid's progress is refreshed
STOP_FILE = ".stop"  # written into the experiment directory when the grid is interrupted


def start_order(pending: list[Job], left: dict[str, float]) -> list[Job]:
    """The order in which `pending` jobs start: higher priority first, and among equals
    the most work `left` first (job key -> work; grid order where it is unknown)."""
    return sorted(pending, key=lambda j: (j.priority, left.get(j.key, 0.0)), reverse=True)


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
    """A job folder's files by relative name (its lock file stays where it is)."""
    return {name: path.read_bytes() for name, path in _job_files(folder, results=True)}


SYNC_EVERY_S = 60.0  # how often a cluster's task sends its job's changed files back
SYNC_TIMEOUT_S = 120.0  # how long a send, or the driver's take, waits for the sink

Files = dict[str, bytes | None]  # a job's files by relative name; None: removed


class FileSink:
    """The driver's mailbox (a Ray actor) for the files that a cluster's tasks send while
    they run, by job key, until the driver takes them (`_run_on_ray`). A job taken with
    `close` takes no more: a send that arrives after its task returned is dropped."""

    def __init__(self) -> None:
        self.files: dict[str, Files] = {}
        self.closed: set[str] = set()

    def put(self, key: str, files: Files) -> None:
        if key not in self.closed:
            self.files.setdefault(key, {}).update(files)

    def take(self, key: str | None = None, close: bool = False) -> dict[str, Files]:
        """Every job's files sent since the last take, or only `key`'s."""
        if key is None:
            taken, self.files = self.files, {}
            return taken
        if close:
            self.closed.add(key)
        return {key: self.files.pop(key)} if key in self.files else {}


class FileSync:
    """While active, sends a running job's changed and removed files (`Files`) to `send`
    every `every_s` seconds, from a thread of its own, so that a driver killed outright
    (`kill -9`, a lost node) keeps what the job saved up to the last send. `known` are the
    files the job started with, name -> content, which need not be sent again.

    Files are read in name order, so that a training's checkpoint is read before the
    progress rows appended after it, and an episode's summary before its trajectory (the
    driver writes them the other way round, `_write_tree`). prhea replaces its files
    atomically (their temporary files are skipped), except the rows appended to
    progress.csv and the TensorBoard events, whose torn last row a resume drops.
    `results.json` is left to the task's return, which marks the job finished. Leaving
    waits for a send under way, even when interrupted, so every send is done before the
    task returns; `removed()` then names the files to remove beside that return's."""

    def __init__(
        self,
        folder: Path,
        send: Callable[[Files], None],
        every_s: float,
        known: dict[str, bytes] | None = None,
    ):
        self.folder, self.send, self.every_s = folder, send, every_s
        # name -> SHA-256 of the content the driver has
        self._known = {name: _digest(data) for name, data in (known or {}).items()}
        self._stop, self._done = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._loop, name="prhea-file-sync", daemon=True)

    def __enter__(self) -> FileSync:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        interrupted = None
        # its own event, not join(): a join interrupted by a signal marks the thread
        # stopped while it runs on (CPython 3.11's Thread._wait_for_tstate_lock)
        while not self._done.is_set():
            try:
                self._done.wait()
            except KeyboardInterrupt as error:  # Ray's cancel, mid-send: wait for it still
                interrupted = error
        if interrupted is not None:
            raise interrupted

    def _loop(self) -> None:
        try:
            while not self._stop.wait(self.every_s):
                with contextlib.suppress(Exception):  # a driver gone: the next send retries
                    self.send_changed()
        finally:
            self._done.set()

    def send_changed(self) -> int:
        """Send the files changed or removed since the last send; returns how many."""
        changed: Files = {}
        digests: dict[str, bytes] = {}
        for name, path in _job_files(self.folder):
            try:
                data = path.read_bytes()
            except OSError:  # replaced or removed since the listing
                continue
            digest = _digest(data)
            digests[name] = digest
            if self._known.get(name) != digest:
                changed[name] = data
        changed.update(dict.fromkeys(set(self._known) - set(digests)))
        if changed:
            self.send(changed)
            self._known = digests
        return len(changed)

    def removed(self, present: dict[str, bytes]) -> list[str]:
        """The files the driver has (as far as this sync knows) that are not `present`."""
        return sorted(set(self._known) - set(present))


def _digest(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()


def _job_files(folder: Path, results: bool = False) -> list[tuple[str, Path]]:
    """A job folder's files, by relative name in name order, less its lock file, atomic
    writes' temporary files and (unless `results`) its `results.json`."""
    found = []
    for path in sorted(folder.rglob("*")):
        if path.name == LOCK_FILE or _is_temporary(path):
            continue
        if path.name == "results.json" and not results:
            continue
        with contextlib.suppress(OSError):
            if path.is_file():
                found.append((str(path.relative_to(folder)), path))
    return found


def _is_temporary(path: Path) -> bool:
    """An atomic write's temporary file (`prhea.files.atomic_write_bytes`)."""
    return path.name.startswith(".") and path.name.endswith(".tmp")


def _write_tree(folder: Path, files: Files) -> None:
    """Write the files a (Ray) task returned or sent, and remove those it names with None;
    each must lie inside `folder`. The order is the one the job wrote them in, so that a
    driver killed midway leaves what a job killed there would: in reverse name order
    (train/ before episodes/, progress.csv before checkpoint.npz, an episode's trajectory
    before its summary), then the removals, then results.json, which marks the job
    finished."""
    root = folder.resolve()
    for name in files:
        target = (folder / name).resolve()
        if Path(name).is_absolute() or not target.is_relative_to(root):
            raise ExperimentError(f"a job returned the file {name!r}, outside its {folder}")
    names = sorted((n for n in files if Path(n).name != LOCK_FILE), reverse=True)
    for name in sorted(names, key=lambda n: (n == "results.json", files[n] is None)):
        data = files[name]
        if data is None:
            (folder / name).unlink(missing_ok=True)
        else:
            atomic_write_bytes(folder / name, data)


def _run_job_portable(
    job: Job,
    files: dict[str, bytes],
    threads: int,
    origin: dict[str, Any] | None = None,
    sink: Any = None,
    sync_every_s: float = SYNC_EVERY_S,
) -> tuple[dict[str, Any] | BaseException, Files]:
    """`run_job` in a private folder of whichever machine runs it. The job's files travel
    both ways by value, so the experiment directory need not be on shared storage.
    Returns the results, or the error the job stopped with (an interrupt: Ray's cancel),
    with the job's files either way: what a stopped training checkpointed and the episodes
    a stopped evaluation finished come back as they would stay in a local job's folder.
    `origin` (`_origin`) is where the grid runs: a model file the job names (`xml_file`)
    is looked up as the grid's command would, and must be the same file there. With a
    `sink` (the driver's `FileSink` actor) the job's changed files also go to it every
    `sync_every_s` seconds while it runs (`FileSync`)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="prhea-job-") as folder:
        _write_tree(Path(folder), files)
        sync = None
        if sink is not None:
            import ray

            def send(changed: Files) -> None:
                ray.get(sink.put.remote(job.key, changed), timeout=SYNC_TIMEOUT_S)

            sync = FileSync(Path(folder), send, sync_every_s, known=files)
        try:
            with sync or contextlib.nullcontext(), _in_directory((origin or {}).get("cwd")):
                _check_model_files(job, (origin or {}).get("env_files"))
                outcome: dict[str, Any] | BaseException = run_job(job, Path(folder), threads)
        except BaseException as exc:  # noqa: BLE001 - returned, with the files, to the driver
            outcome = _transportable(exc)
        present = _read_tree(Path(folder))
        # what the job removed (a finished episode's partial file) goes from the driver too
        gone = sync.removed(present) if sync else sorted(set(files) - set(present))
        return outcome, {**present, **dict.fromkeys(gone)}


def _origin(job: Job) -> dict[str, Any]:
    """Where the grid's command runs, for a job that a cluster node runs: the directory a
    relative model file is relative to, and the SHA-256 of the job's model files there."""
    return {"cwd": os.getcwd(), "env_files": job.env_files()}


@contextlib.contextmanager
def _in_directory(path: str | None) -> Iterator[None]:
    """Run in `path` where this machine has it (a cluster's shared storage), else here."""
    if not path or not os.path.isdir(path):
        yield
        return
    before = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)


def _check_model_files(job: Job, expected: dict[str, str] | None) -> None:
    """Refuse to run a job whose model files differ on this node from the grid's own: its
    results would be another model's under the grid's name."""
    if expected is None:
        return
    from prhea.sim.userenv import resolve_env_kwargs

    here = job.env_files()
    for key, sha in expected.items():
        if here.get(key) != sha:
            path = resolve_env_kwargs(job.env_kwargs).get(key)
            state = "is missing" if here.get(key) == "missing" else "is not the grid's file"
            raise ExperimentError(
                f"{key} {path} {state} on the Ray node {socket.gethostname()}; every node of "
                "a cluster needs the model files at the same path as the machine the grid "
                "runs on (shared storage, or a copy)"
            )


def _transportable(error: BaseException) -> BaseException:
    """`error`, or where Ray could not send it back (an exception that does not pickle),
    an ExperimentError with its text, so that the job's files still come back with it."""
    import pickle  # Ray's own transport; nothing is stored with it

    try:
        pickle.loads(pickle.dumps(error))
    except Exception:
        return ExperimentError(f"{type(error).__name__}: {error}")
    return error


def _run_job_here(job: Job, folder: str, threads: int) -> tuple[dict[str, Any], dict]:
    """`run_job` in the job's own folder, for a Ray of this machine's own: its checkpoints
    and finished episodes land in the experiment directory as they are written, so that a
    stop or a failure keeps them, as in the local pool."""
    return run_job(job, Path(folder), threads), {}


def _shares_disk(address: str) -> bool:
    """Whether the Ray at `address` runs its tasks on this machine's disk: a Ray of this
    machine's own does; a cluster's tasks get the jobs' files by value."""
    return address == "local"


def select_jobs(jobs: list[Job], only: tuple[str, ...] = ()) -> list[Job]:
    """The jobs whose key (TASK/ALGO/seedN) matches one of the shell-style patterns `only`
    (all of them without patterns); a pattern that matches no job is an error."""
    if not only:
        return list(jobs)
    for pattern in only:
        if not any(fnmatch.fnmatchcase(job.key, pattern) for job in jobs):
            raise ExperimentError(
                f"--only {pattern!r} matches none of the grid's jobs, which are TASK/ALGO/seedN "
                f"(e.g. {jobs[0].key}; patterns like 'Hopper-v5/*' or '*/ppo/seed1')"
            )
    return [job for job in jobs if any(fnmatch.fnmatchcase(job.key, p) for p in only)]


def check_out(out: Path) -> None:
    """Refuse an experiment directory that is, or lies inside, a directory of another kind
    (a training run, a job's folder; or inside another experiment): its jobs' folders and
    files would mix with that one's), and a file."""
    if Path(out).exists() and not Path(out).is_dir():
        raise ExperimentError(f"--out {out} is a file; give the experiment a directory")
    for folder in (out, *Path(out).resolve().parents):
        kind = directory_kind(folder)
        if kind is None or (folder is out and kind == "an experiment directory"):
            continue
        where = "is" if folder is out else f"lies inside {folder}, which is"
        raise ExperimentError(
            f"--out {out} {where} {kind}; give the experiment a directory of its own"
        )


def saved_name(out: Path) -> str | None:
    """The name of the grid that last ran in experiment directory `out`; None if none did."""
    try:
        return json.loads((out / "grid.json").read_text())["name"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_planners(jobs: list[Job], env_kwargs: dict[str, dict[str, Any]]) -> None:
    """Refuse, before any job runs, a planner that cannot be built on its task (the one a
    job plays with, and p-RHEA's training one), as `Planner` would refuse it once the job
    runs: elites at or above the population size, which follows each task's action size,
    or a cycle (or p-RHEA's replay buffer) that would not fit in the free memory.
    `env_kwargs` are the grid's, by task."""
    from prhea.config import MemoryBoundError
    from prhea.planner import check_memory, population_size
    from prhea.sim import make_env, make_forward_model
    from prhea.train import TrainConfig, check_buffer_memory

    by_task: dict[str, list[tuple[str, Any, int]]] = {}
    for job in jobs:
        configs = [] if job.algo.kind == "ppo" else [(job.planner_config(), 0)]
        if job.algo.kind == "prhea":
            train = TrainConfig(env_id=job.task, **job.algo.train_settings())
            configs.append((train.planner_config(), train.buffer_size))
        by_task.setdefault(job.task, []).extend((job.key, c, b) for c, b in configs)
    for task, checks in by_task.items():
        env = make_env(task, **env_kwargs.get(task, {}))
        model = make_forward_model(env, 1)
        try:
            for key, config, buffer_size in checks:
                try:
                    size = population_size(config, model.action_dim)
                    dim = (config.knots or config.horizon) * model.action_dim
                    check_memory(config, model, dim, size)
                    check_buffer_memory(buffer_size, model.obs_dim, model.action_dim)
                except (PlannerSettingsError, MemoryBoundError) as exc:
                    raise ExperimentError(f"{key}: {exc}") from None
        finally:
            model.close()
            env.close()


def run_experiment(
    grid: Grid,
    out: Path,
    workers: int | None = None,
    progress: Callable[[int, int, int, float], None] | None = None,
    ray_address: str | None = None,
    force: bool = False,
    only: tuple[str, ...] = (),
    cores: int | None = None,
) -> list[dict[str, Any]]:
    """Run every unfinished job of `grid` under `out` (or those that `only`'s patterns
    select, `select_jobs`), `workers` at a time, on `cores` simulation threads in all
    (default: the cores this process may run on), holding `out`'s lock. Job directories
    whose settings differ from the grid's are refused, or with `force` deleted and rerun
    (`changed_jobs`).

    With `ray_address` ("local" for a Ray started here), the jobs are Ray tasks of
    `threads` CPUs each. The unfinished jobs start in order of their estimated work left,
    the largest first, so that the grid does not end with one long job running alone
    (`start_order`). A job that fails does not stop the others: once they are done, an
    `ExperimentError` names every failed job with its error.
    `progress(done, running, total, seconds_left)` is called as jobs start and finish, and
    every `PROGRESS_EVERY_S` between (`TimeLeft` estimates the time left)."""
    jobs = select_jobs(jobs_of(grid), only)
    check_out(out)
    _check_installed(jobs, out, ray_address)  # before any job directory is touched
    if ray_address not in (None, "local"):
        _check_reachable(ray_address)
    with locked(out, "experiment directory"):
        return _run_experiment_locked(grid, jobs, out, workers, progress, ray_address, force, cores)


def _run_experiment_locked(
    grid: Grid,
    jobs: list[Job],
    out: Path,
    workers: int | None,
    progress: Callable[[int, int, int, float], None] | None,
    ray_address: str | None,
    force: bool,
    cores: int | None,
) -> list[dict[str, Any]]:
    _open_jobs(jobs, out, force)
    atomic_write_bytes(out / "grid.json", json.dumps(asdict(grid), indent=1).encode())
    cores = cores or default_threads()
    workers = max(1, min(workers or cores, len(jobs)))
    threads = max(1, cores // workers)
    results: dict[str, dict[str, Any]] = {}
    pending = []
    for job in jobs:
        path = out / job.key / "results.json"
        if path.exists():
            results[job.key] = read_results(path)
        else:
            pending.append(job)
    try:
        time_left: TimeLeft | None = TimeLeft(jobs, out, jobs_of(grid))
        pending = start_order(pending, time_left.work()[1])
    except Exception:  # a job file it cannot read: the jobs say so themselves, in grid order
        time_left = None
        pending = start_order(pending, {})

    def report(running: int, slots: int) -> None:
        if progress is None:
            return
        seconds = math.nan
        with contextlib.suppress(Exception):  # a file read mid-write must not stop a grid
            seconds = time_left.seconds(slots) if time_left is not None else math.nan
        progress(len(results), running, len(jobs), seconds)

    failed: dict[str, str] = {}

    def finished(job: Job, outcome: dict[str, Any] | BaseException) -> None:
        # a job's error is reported when the others are done: it does not stop them
        if isinstance(outcome, BaseException):
            failed[job.key] = " ".join(f"{type(outcome).__name__}: {outcome}".split())
        else:
            results[job.key] = outcome

    report(0, workers)
    if ray_address is not None:
        with _sigterm_interrupts():  # so that a SIGTERM still shuts Ray down
            # a Ray of its own runs `workers` tasks at once, as the pool would
            ray_cpus = workers * threads
            for job, outcome in _run_on_ray(pending, out, threads, ray_address, report, ray_cpus):
                finished(job, outcome)
        report(0, workers)
        return _all_results(jobs, results, failed)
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
                        finished(futures[future], _outcome(future))
            except BaseException:
                _stop_pool(pool, stop_file)
                raise
    finally:
        stop_file.unlink(missing_ok=True)
    report(0, workers)
    return _all_results(jobs, results, failed)


def _outcome(future: Any) -> dict[str, Any] | BaseException:
    """A finished job's results, or the error it stopped with. An interruption, and a pool
    whose worker died, stop the grid."""
    try:
        return future.result()
    except (JobInterruptedError, BrokenProcessPool):
        raise
    except Exception as exc:
        return exc


def _all_results(
    jobs: list[Job], results: dict[str, dict[str, Any]], failed: dict[str, str]
) -> list[dict[str, Any]]:
    if failed:
        listed = "; ".join(f"{key}: {message}" for key, message in sorted(failed.items()))
        noun = "job" if len(jobs) == 1 else "jobs"
        raise ExperimentError(
            f"{len(failed)} of {len(jobs)} {noun} failed{_others(jobs, failed)} ({listed})"
        )
    return [results[job.key] for job in jobs]


def _others(jobs: list[Job], failed: dict[str, str]) -> str:
    others = len(jobs) - len(failed)
    return "" if not others else ", the other finished" if others == 1 else ", the others finished"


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


def _init_ray(ray: Any, address: str, cores: int | None = None) -> None:
    """Connect to the Ray cluster at `address`, or start one here ("local") of `cores` CPUs
    (default: this machine's cores), whose workers run at the user's own priority (Ray's
    default is nice 15, and beside any other busy process a grid's Ray workers would crawl:
    seen here, a 4-job grid that takes a minute did not finish in 10 with 6 processes
    beside it)."""
    before = signal.getsignal(signal.SIGTERM)
    if address == "local":
        ray.init(
            # a new Ray of this machine's own, even where a cluster runs here: without an
            # address Ray joins it, and refuses num_cpus then
            address="local",
            num_cpus=cores or default_threads(),
            include_dashboard=False,
            log_to_driver=False,
            _system_config={"worker_niceness": 0},
        )
    else:
        try:
            ray.init(address=address, log_to_driver=False)
        except ConnectionError as exc:  # "auto" with no cluster here, among others
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if "Could not find any running Ray instance" in reason:
                reason = "none runs here"  # Ray's text names options of its own CLI
            raise ExperimentError(
                f"--ray {address}: no Ray cluster to join ({reason}); start one with `ray "
                "start --head`, or give --ray without an address to run on a Ray of this "
                "machine's own"
            ) from None
    if before is not None and threading.current_thread() is threading.main_thread():
        # Ray's driver puts a crash dump on SIGTERM; the grid's own stop comes back
        signal.signal(signal.SIGTERM, before)


def _check_installed(jobs: list[Job], out: Path, ray_address: str | None) -> None:
    """Refuse a grid whose unfinished jobs need an optional extra that is not installed."""
    from importlib.util import find_spec

    if ray_address is not None and find_spec("ray") is None:
        raise ExperimentError("--ray needs Ray: pip install 'prhea[ray]'")
    ppo = [
        job.key
        for job in jobs
        if job.algo.kind == "ppo" and not (out / job.key / "results.json").exists()
    ]
    if ppo and (find_spec("stable_baselines3") is None or find_spec("torch") is None):
        named = ", ".join(ppo[:3]) + (f" and {len(ppo) - 3} more" if len(ppo) > 3 else "")
        raise ExperimentError(
            f"the grid's ppo jobs ({named}) need Stable-Baselines3: pip install 'prhea[baselines]'"
        )


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Refuse a HOST:PORT (or ray://HOST:PORT) that nothing listens on, which Ray itself
    would retry for minutes; "auto" and other forms are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ExperimentError(
            f"--ray {address}: no Ray cluster answers there ({exc.strerror or exc}); start "
            "one with `ray start --head`, or give --ray without an address to run on this "
            "machine"
        ) from None


def _named_here(error: BaseException, folder: Path) -> BaseException:
    """`error` of a Ray task, its private copy of the job's folder (`_run_job_portable`)
    named as the job's folder here, where the user finds the files."""
    message = re.sub(r"/\S*?prhea-job-[^/\s]+", str(folder), str(error))
    if message == str(error):
        return error
    try:
        return type(error)(message)
    except Exception:  # an exception class that takes other arguments
        return ExperimentError(f"{type(error).__name__}: {message}")


RAY_STOP_WAIT_S = 60.0  # how long a stopped grid waits for its Ray tasks to stop


def _make_sink(ray: Any) -> Any:
    """A `FileSink` actor on the driver's own node, which lives as long as the driver."""
    options: dict[str, Any] = {"num_cpus": 0}
    with contextlib.suppress(Exception):  # a Ray without node affinity places it anywhere
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        node = ray.get_runtime_context().get_node_id()
        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node, soft=False)
    return ray.remote(**options)(FileSink).remote()


def _run_on_ray(
    jobs: list[Job],
    out: Path,
    threads: int,
    address: str,
    report: Callable[[int, int], None],
    cores: int | None = None,
):
    """Yield (job, result), or (job, the error it stopped with), as Ray tasks finish; each
    finished task's files are written under `out`.
    On a Ray of this machine's own ("local") the tasks run in the jobs' folders; on a
    cluster a task sends its job's changed files every SYNC_EVERY_S seconds while it runs
    (to a `FileSink` actor, which the driver empties into the jobs' folders as it waits),
    and all of them when it ends. A stop asks the running tasks to stop first (Ray's cancel
    interrupts them as Ctrl-C does a local job), waits up to RAY_STOP_WAIT_S for them, and
    keeps what they saved; a driver killed outright keeps what the last sends brought."""
    try:
        import ray
    except ImportError as exc:  # installed (`_check_installed`) but broken
        raise ExperimentError(f"--ray: Ray is installed but does not import ({exc})") from None
    _init_ray(ray, address, cores)
    here = _shares_disk(address)

    def synced(key: str | None = None) -> None:
        """Write what the running tasks sent into their folders; with `key`, only that
        job's, whose task has returned (it sends no more)."""
        if sink is None:
            return
        taken = ray.get(sink.take.remote(key, close=key is not None), timeout=SYNC_TIMEOUT_S)
        for job_key, files in taken.items():
            with contextlib.suppress(Exception):  # one job's unwritable file spares the others
                _write_tree(out / job_key, files)

    def returned(ref: Any) -> tuple[Job, dict[str, Any] | BaseException]:
        """A finished task's outcome, its files written to its job's folder here."""
        job = refs[ref]
        try:
            outcome, files = ray.get(ref)
        except ray.exceptions.RayTaskError as exc:  # a task that ran in place
            cause = getattr(exc, "cause", None)
            outcome = cause if isinstance(cause, BaseException) else exc
            files = {}
        except ray.exceptions.RayError as exc:  # its worker or node died: a failed job
            outcome = ExperimentError(
                f"its Ray task was lost ({type(exc).__name__}); a rerun goes on from the "
                "files it had sent"
            )
            files = {}
        # what it sent while it ran first: its sends were done before it returned, and its
        # last files are newer
        with contextlib.suppress(Exception):
            synced(job.key)
        _write_tree(out / job.key, files)
        if isinstance(outcome, BaseException):
            outcome = _named_here(outcome, out / job.key)
        return job, outcome

    sink = None
    try:
        if here:
            task = ray.remote(num_cpus=threads)(_run_job_here)
        else:
            # no retry: a retried task would start again from the files it was given, and
            # its sends would overwrite the newer ones that its first try sent
            task = ray.remote(num_cpus=threads, max_retries=0)(_run_job_portable)
            sink = _make_sink(ray)
        refs = {}
        for job in jobs:
            folder = out / job.key
            if here:
                refs[task.remote(job, str(folder.resolve()), threads)] = job
                continue
            files = _read_tree(folder) if folder.exists() else {}
            refs[task.remote(job, files, threads, _origin(job), sink, SYNC_EVERY_S)] = job
        remaining = list(refs)
        try:
            slots = max(1, int(ray.cluster_resources().get("CPU", threads)) // threads)
        except Exception:  # only the progress display needs it
            slots = 1
        try:
            while remaining:
                report(min(len(remaining), slots), slots)
                done, remaining = ray.wait(remaining, num_returns=1, timeout=PROGRESS_EVERY_S)
                with contextlib.suppress(Exception):  # best effort: the return brings all
                    synced()
                if not done:
                    continue
                job, outcome = returned(done[0])
                if isinstance(outcome, JobInterruptedError | KeyboardInterrupt):
                    raise outcome  # a task stopped from outside the grid stops it
                yield job, outcome
        except BaseException:  # on a cluster, tasks outlive the driver unless cancelled
            # asked to stop first: trainings checkpoint as they stop, evaluations keep the
            # episodes they finished, and a cluster's tasks send those files back
            with handling(signal.SIG_IGN):
                for ref in remaining:
                    with contextlib.suppress(Exception):
                        ray.cancel(ref)
                with contextlib.suppress(Exception):
                    stopped, remaining = ray.wait(
                        remaining, num_returns=len(remaining), timeout=RAY_STOP_WAIT_S
                    )
                    for ref in stopped:
                        with contextlib.suppress(Exception):
                            returned(ref)
                with contextlib.suppress(Exception):  # the tasks that did not stop in time
                    synced()
            for ref in remaining:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        ray.shutdown()
