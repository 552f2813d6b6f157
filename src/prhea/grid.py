"""Experiment grids: a TOML file of tasks x algorithms x seeds, parsed strictly into jobs.

A grid file (see `examples/`) has the keys `name`, `tasks`, `seeds`, `episodes`,
`max_steps` and a list of `[[algos]]`. An algorithm has a `name` (its directory), a kind
(`algo`: "rhea", "prhea" or "ppo"), the play settings `horizon` and `generations` (planners),
and optionally:
- `tasks`, `seeds`, `episodes`, `max_steps`: its own, instead of the grid's. `seeds`,
  `episodes` and `max_steps` may be one value or a table per task, such as
  `episodes = { "*" = 3, "Ant-v5" = 1 }` ("*": every task not listed; a task neither
  listed nor covered by "*" takes the grid's value);
- `budget`: the training budget, one value or a table per task (p-RHEA: simulator steps,
  default the paper's; PPO: env steps, default 1M, the paper's PPO2 column);
- `planner`: a table of planner settings (the options of `prhea play`, with underscores:
  `optimizer`, `knots`, `interpolation`, `elites`, `temperature`, `population_size`, ...)
  for play, and for p-RHEA's training too;
- `train`: a table of p-RHEA's training settings (the options of `prhea train`, with
  underscores: `learning_rate`, `buffer_size`, `value_target_tau`, ...). p-RHEA trains
  with the paper's H = 20, NG = 5 unless `train` sets them, whatever H and NG it plays with;
- `priority`: jobs of a higher priority start first (default 0; then the most work first),
  one value or a table per task, e.g. `priority = { "Hopper-v5" = 1 }` to have a cheap
  task's trainings done before an expensive one's;
- `episode_seed`: evaluation episode i resets the env with `episode_seed + i`, one value or
  a table per task (default `10000 x (seed + 1) + i`, so that each training seed plays its
  own env seeds). `episode_seed = 100` plays the seeds on which prhea's priors are
  measured (`prhea play --seed 100 --episodes 5`). A job that has not played an episode
  yet may change it.

A grid's `env_kwargs` table gives a task's `gymnasium.make` keyword arguments, e.g.
`env_kwargs = { "Hopper-v5" = { xml_file = "my_hopper.xml" } }` (a path, absolute or
relative to the directory prhea runs in; the jobs record the file's SHA-256, and a job
whose file was edited since it ran counts as changed).

Every key is checked: unknown keys, wrong types, unsafe names (they become directories),
and values out of range are refused in one line naming the file and the key
(`ExperimentError`).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prhea.config import PlannerConfig, default_budget

KINDS = ("rhea", "prhea", "ppo")
PPO_BUDGET = 1_000_000  # env steps: the paper's PPO2 column is OpenAI Baselines' at 1M
MAX_SEED = 2**31 - 1  # evaluation seeds are 10000 x (seed + 1) + i, within Gymnasium's range
EPISODE_SEED_STRIDE = 10_000  # default evaluation seeds: 10000 x (training seed + 1) + i
ALL_TASKS = "*"
# Directory names: letters, digits, and . _ - : (a Gymnasium id like "Hopper-v5"); no "..".
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:-]*")
_GRID_KEYS = {"name", "tasks", "seeds", "episodes", "max_steps", "algos", "env_kwargs"}
_ALGO_KEYS = {
    "name",
    "algo",
    "horizon",
    "generations",
    "tasks",
    "seeds",
    "episodes",
    "max_steps",
    "budget",
    "planner",
    "train",
    "priority",
    "episode_seed",
}
# TrainConfig fields a grid may not set in `train`: they are the job's own.
_JOB_OWNED = {"env_id", "seed", "budget"}


class ExperimentError(ValueError):
    """A grid file that cannot be run; the message says what is wrong and where."""


PerTask = dict[str, Any]  # task id or "*" -> value


@dataclass(frozen=True)
class Algo:
    """One algorithm of a grid, as written (per-task values are resolved into `Job`s)."""

    name: str
    kind: str  # "rhea", "prhea" or "ppo"
    horizon: int = 20
    generations: int = 20
    budget: PerTask = field(default_factory=dict)
    """Training budget per task id ("*": every task); a task not covered gets the kind's
    default (p-RHEA: the paper's; PPO: 1M env steps)."""
    tasks: tuple[str, ...] | None = None
    seeds: PerTask = field(default_factory=dict)
    episodes: PerTask = field(default_factory=dict)
    max_steps: PerTask = field(default_factory=dict)
    planner: dict[str, Any] = field(default_factory=dict)
    """PlannerConfig fields for play, beyond horizon and generations."""
    train: dict[str, Any] = field(default_factory=dict)
    """p-RHEA training settings (TrainConfig fields)."""
    priority: PerTask = field(default_factory=dict)
    """Start priority per task id ("*": every task; default 0): jobs of a higher priority
    start first, and among equals the most work left first. It orders the work only, so it
    is not part of a job's settings."""
    episode_seed: PerTask = field(default_factory=dict)
    """The env seed of evaluation episode 0 per task id ("*": every task); episode i resets
    with it + i. Default: 10000 x (seed + 1)."""

    def train_settings(self) -> dict[str, Any]:
        """The TrainConfig fields p-RHEA trains with: the planner table sets the optimiser
        for training too, and the train table overrides it."""
        return {**self.planner, **self.train}


@dataclass(frozen=True)
class Grid:
    name: str
    tasks: tuple[str, ...]
    algos: tuple[Algo, ...]
    seeds: tuple[int, ...]
    episodes: int
    max_steps: int | None = None
    env_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Keyword arguments of `gymnasium.make` per task id."""


@dataclass(frozen=True)
class Job:
    """One task x algorithm x seed, with its settings resolved."""

    task: str
    algo: Algo
    seed: int
    episodes: int
    max_steps: int | None
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.task}/{self.algo.name}/seed{self.seed}"

    @property
    def priority(self) -> int:
        return int(_for_task(self.algo.priority, self.task) or 0)

    @property
    def budget(self) -> int:
        """The training budget: simulator steps (p-RHEA), env steps (PPO), 0 (RHEA)."""
        if self.algo.kind == "rhea":
            return 0
        value = _for_task(self.algo.budget, self.task)
        if value is not None:
            return int(value)
        return default_budget(self.task) if self.algo.kind == "prhea" else PPO_BUDGET

    @property
    def episode_seed(self) -> int | None:
        """The grid's seed of evaluation episode 0, or None for the default."""
        value = _for_task(self.algo.episode_seed, self.task)
        return None if value is None else int(value)

    def env_seed(self, episode: int) -> int:
        """The env seed that evaluation episode `episode` resets with."""
        first = self.episode_seed
        if first is None:  # evaluation episodes of different training seeds differ
            first = EPISODE_SEED_STRIDE * (self.seed + 1)
        return first + episode

    def planner_config(self) -> PlannerConfig:
        """The planner it plays with (RHEA and p-RHEA)."""
        return PlannerConfig(
            horizon=self.algo.horizon, generations=self.algo.generations, **self.algo.planner
        )

    def env_files(self) -> dict[str, str]:
        """The SHA-256 of the model files its env kwargs name (`xml_file`)."""
        from prhea.sim.userenv import env_files

        return env_files(self.env_kwargs)

    def settings(self) -> dict[str, Any]:
        """Everything that decides the job's results, as JSON values: a job directory
        remembers it, and a rerun of an edited grid is checked against it."""
        return {
            "task": self.task,
            "algo": self.algo.name,
            "kind": self.algo.kind,
            "seed": self.seed,
            "episodes": self.episodes,
            "max_steps": self.max_steps,
            "budget": self.budget,
            "horizon": self.algo.horizon if self.algo.kind != "ppo" else None,
            "generations": self.algo.generations if self.algo.kind != "ppo" else None,
            "planner": dict(sorted(self.algo.planner.items())),
            "train": dict(sorted(self.algo.train.items())),
            "env_kwargs": dict(sorted(self.env_kwargs.items())),
            "env_files": self.env_files(),
            "episode_seed": self.episode_seed,
        }


def grid_from_json(data: dict[str, Any]) -> Grid:
    """The `Grid` that `dataclasses.asdict` wrote (an experiment's `grid.json`)."""
    algos = tuple(
        Algo(
            **{
                **a,
                "tasks": tuple(a["tasks"]) if a.get("tasks") is not None else None,
                # (files from before per-task priorities hold one integer)
                "priority": _per_task_json(a.get("priority", {})),
                "episode_seed": a.get("episode_seed", {}),
            }
        )
        for a in data["algos"]
    )
    return Grid(
        **{**data, "tasks": tuple(data["tasks"]), "seeds": tuple(data["seeds"]), "algos": algos}
    )


def _per_task_json(value: Any) -> PerTask:
    return value if isinstance(value, dict) else {ALL_TASKS: value}


def _for_task(values: PerTask, task: str) -> Any:
    if task in values:
        return values[task]
    return values.get(ALL_TASKS)


def jobs_of(grid: Grid) -> list[Job]:
    """The grid's jobs, task by task, algorithm by algorithm, seed by seed."""
    jobs = []
    for task in grid.tasks:
        for algo in grid.algos:
            if algo.tasks is not None and task not in algo.tasks:
                continue
            seeds = _for_task(algo.seeds, task)
            episodes = _for_task(algo.episodes, task)
            max_steps = _for_task(algo.max_steps, task)
            for seed in grid.seeds if seeds is None else seeds:
                jobs.append(
                    Job(
                        task,
                        algo,
                        seed,
                        grid.episodes if episodes is None else episodes,
                        grid.max_steps if max_steps is None else max_steps,
                        grid.env_kwargs.get(task, {}),
                    )
                )
    return jobs


# -- parsing -------------------------------------------------------------------------------------
class _Reader:
    """Typed reads of one table of a grid file, with errors that name the file and key."""

    def __init__(self, path: Path, table: dict[str, Any], where: str, allowed: set[str]) -> None:
        self.path, self.table, self.where = path, table, where
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.error(
                f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                f"(known: {', '.join(sorted(allowed))})"
            )

    def error(self, message: str) -> ExperimentError:
        return ExperimentError(f"grid {self.path}: {self.where}{message}")

    def has(self, key: str) -> bool:
        return key in self.table

    def integer(self, key: str, default: int | None, minimum: int, maximum: int | None = None):
        if key not in self.table:
            return default
        return self.check_int(key, self.table[key], minimum, maximum)

    def check_int(self, key: str, value: Any, minimum: int, maximum: int | None = None) -> int:
        if isinstance(value, float) and value.is_integer():  # TOML reads 1e6 as a float
            raise self.error(
                f"{key} must be an integer, got {value!r} (TOML reads 1e6 as a float: write "
                f"{int(value):_})"
            )
        if isinstance(value, dict) and key in ("episodes", "max_steps", "seeds"):
            raise self.error(
                f"{key} must be an integer, got a table: tables per task are for the "
                f"[[algos]] tables' {key}"
            )
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(f"{key} must be an integer, got {value!r}")
        if value < minimum or (maximum is not None and value > maximum):
            bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
            raise self.error(f"{key} must be {bound}, got {value}")
        return value

    def name(self, key: str, value: Any) -> str:
        if not isinstance(value, str):
            raise self.error(f"{key} must be a string, got {value!r}")
        if not _SAFE_NAME.fullmatch(value) or ".." in value:
            raise self.error(
                f"{key} {value!r} is not a safe directory name (letters, digits, . _ - :)"
            )
        return value

    def names(self, key: str, required: bool) -> tuple[str, ...] | None:
        if key not in self.table:
            if required:
                raise self.error(f"needs {key}, a list of names")
            return None
        values = self.table[key]
        if not isinstance(values, list) or not values:
            raise self.error(f"{key} must be a non-empty list, got {values!r}")
        names = tuple(self.name(key, v) for v in values)
        _no_repeats(self, key.rstrip("s"), names)
        return names

    def seeds(self, key: str, value: Any) -> tuple[int, ...]:
        if not isinstance(value, list) or not value:
            raise self.error(f"{key} must be a non-empty list of integers, got {value!r}")
        seeds = tuple(self.check_int(key, s, 0, MAX_SEED) for s in value)
        _no_repeats(self, "seed", seeds)
        return seeds

    def per_task(self, key: str, tasks: tuple[str, ...], read) -> PerTask:
        """One value for every task, or a table of task -> value ("*": the others)."""
        if key not in self.table:
            return {}
        value = self.table[key]
        if not isinstance(value, dict):
            return {ALL_TASKS: read(key, value)}
        out = {}
        for task, item in value.items():
            if task != ALL_TASKS and task not in tasks:
                raise self.error(f"{key} names {task!r}, which is not one of its tasks")
            out[task] = read(f"{key}.{task}", item)
        return out

    def table_of(self, key: str) -> dict[str, Any]:
        value = self.table.get(key, {})
        if not isinstance(value, dict):
            raise self.error(f"{key} must be a table, got {value!r}")
        return dict(value)


def _no_repeats(reader: _Reader, kind: str, names) -> None:
    repeated = sorted({str(n) for n in names if list(names).count(n) > 1})
    if repeated:  # two jobs would share one directory
        raise reader.error(f"{kind} listed twice: {', '.join(repeated)}")


def load_grid(path: Path) -> Grid:
    """Parse and check a grid file; every defect is a `ExperimentError` naming the file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise ExperimentError(f"cannot read grid {path}: {reason}") from None
    top = _Reader(path, raw, "", _GRID_KEYS)
    name = top.name("name", raw.get("name", path.stem))
    tasks = top.names("tasks", required=True)
    if "seeds" not in raw:
        raise top.error("needs seeds, a list of integers")
    seeds = top.seeds("seeds", raw["seeds"])
    episodes = top.integer("episodes", 10, 1)
    max_steps = top.integer("max_steps", None, 1)
    algos_raw = raw.get("algos")
    if not isinstance(algos_raw, list) or not algos_raw:
        raise top.error("needs at least one [[algos]] table")
    algos = tuple(_load_algo(path, i, a, tasks) for i, a in enumerate(algos_raw))
    _no_repeats(top, "algo name", [a.name for a in algos])
    env_kwargs = top.per_task("env_kwargs", tasks, lambda k, v: v)
    for task, kwargs in env_kwargs.items():
        if task == ALL_TASKS or not isinstance(kwargs, dict):
            raise top.error(
                "env_kwargs must be a table of task -> table of keyword arguments, "
                'e.g. env_kwargs = { "Hopper-v5" = { frame_skip = 5 } }'
            )
        if "render_mode" in kwargs:
            raise top.error(
                f"env_kwargs of {task}: render_mode is not an env keyword prhea passes on: "
                "it renders offscreen itself (prhea report's videos)"
            )
    return Grid(name, tasks, algos, seeds, episodes, max_steps, env_kwargs)


def _load_algo(path: Path, index: int, raw: Any, grid_tasks: tuple[str, ...]) -> Algo:
    if not isinstance(raw, dict):
        raise ExperimentError(f"grid {path}: algos[{index}] must be a table")
    label = f"algo {raw.get('name', index)!r}: " if isinstance(raw.get("name"), str) else ""
    r = _Reader(path, raw, label or f"algos[{index}]: ", _ALGO_KEYS)
    if "name" not in raw or "algo" not in raw:
        raise r.error("needs name and algo")
    name = r.name("name", raw["name"])
    kind = raw["algo"]
    if kind not in KINDS:
        raise r.error(f"algo must be one of {', '.join(KINDS)}, got {kind!r}")
    tasks = r.names("tasks", required=False)
    if tasks is not None and not set(tasks) <= set(grid_tasks):
        raise r.error(f"tasks {sorted(set(tasks) - set(grid_tasks))} are not the grid's tasks")
    own_tasks = tasks or grid_tasks
    if kind == "ppo":
        for key in ("horizon", "generations", "planner", "train"):
            if r.has(key):
                what = "a p-RHEA training" if key == "train" else "a planner"
                raise r.error(f"{key} is {what} setting; a ppo algorithm has none")
    elif kind == "rhea" and (r.has("budget") or r.has("train")):
        key = "budget" if r.has("budget") else "train"
        whose = "prhea and ppo" if key == "budget" else "prhea"
        raise r.error(f"rhea does not train: {key} is for {whose}")
    horizon = r.integer("horizon", 20, 1)
    generations = r.integer("generations", 5 if kind == "prhea" else 20, 1)
    algo = Algo(
        name=name,
        kind=kind,
        horizon=horizon,
        generations=generations,
        budget=r.per_task("budget", own_tasks, lambda k, v: r.check_int(k, v, 1)),
        tasks=tasks,
        seeds=r.per_task("seeds", own_tasks, r.seeds),
        episodes=r.per_task("episodes", own_tasks, lambda k, v: r.check_int(k, v, 1)),
        max_steps=r.per_task("max_steps", own_tasks, lambda k, v: r.check_int(k, v, 1)),
        planner=r.table_of("planner"),
        train=r.table_of("train"),
        priority=r.per_task("priority", own_tasks, lambda k, v: r.check_int(k, v, -1000, 1000)),
        episode_seed=r.per_task(
            "episode_seed", own_tasks, lambda k, v: r.check_int(k, v, 0, MAX_SEED)
        ),
    )
    _check_settings(r, algo, own_tasks[0])
    return algo


def _check_settings(r: _Reader, algo: Algo, task: str) -> None:
    """The planner and training tables must build their configs (names, types, ranges)."""
    from prhea.train import TrainConfig

    for key in ("horizon", "generations"):
        if key in algo.planner:
            raise r.error(f"planner.{key}: set {key} on the algorithm itself")
    if algo.kind != "prhea" and "value_weight" in algo.planner:
        raise r.error(f"planner.value_weight is for prhea: {algo.kind} plans without a value")
    if "env_kwargs" in algo.train or "env_kwargs" in algo.planner:
        raise r.error(
            "env_kwargs is the grid's, per task: set env_kwargs = { TASK = { ... } } at its "
            "top level"
        )
    owned = sorted(_JOB_OWNED & set(algo.train))
    if owned:
        where = {"seed": "seeds", "env_id": "tasks", "budget": "budget"}[owned[0]]
        raise r.error(f"train.{owned[0]} is the job's own; set {where} on the algorithm")
    for key, cls, build in (
        ("planner", PlannerConfig, lambda: Job(task, algo, 0, 1, None).planner_config()),
        ("train", TrainConfig, lambda: TrainConfig(env_id=task, **algo.train_settings())),
    ):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        algo_owned = {"horizon", "generations"} if key == "planner" else set()
        settable = sorted(set(fields) - _JOB_OWNED - {"env_kwargs"} - algo_owned)
        for name, value in getattr(algo, key).items():
            if name not in fields:
                raise r.error(f"{key}: unknown setting {name!r} (known: {', '.join(settable)})")
            if not _fits(fields[name].type, value):
                raise r.error(
                    f"{key}.{name} must be {_kind_words(fields[name].type)}, got {value!r}"
                )
        try:
            build()
        except (TypeError, ValueError) as exc:
            # the configs speak in command-line options; a grid names its keys
            text = re.sub(r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", "_"), str(exc))
            for name in (n for n in fields if "_" in n):
                text = re.sub(rf"\b{name.replace('_', '-')}\b", name, text)
            raise r.error(f"{key}: {text}") from None


def _kind_words(annotation: Any) -> str:
    """A config field's annotation as a grid's author reads it: "a whole number", ..."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    words = {"int": "a whole number", "float": "a number", "str": "text", "bool": "true or false"}
    kinds = []
    for part in (p.strip() for p in text.split("|")):
        if part.startswith("Literal"):
            kinds.append("one of " + part[len("Literal[") : -1].replace("'", ""))
        elif part.startswith(("tuple", "list")):
            kinds.append("a list")
        elif part in words and not (part == "int" and "float" in text):
            kinds.append(words[part])
    return " or ".join(dict.fromkeys(kinds)) or text


def _fits(annotation: Any, value: Any) -> bool:
    """Whether a TOML value fits a config field's annotation (a string under
    `from __future__ import annotations`): int, float, str, bool, X | None, tuples."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    options = {part.strip() for part in text.split("|")}
    if value is None:
        return "None" in options
    if isinstance(value, bool):
        return "bool" in options
    if isinstance(value, int):
        return bool(options & {"int", "float"})
    if isinstance(value, float):
        return "float" in options
    if isinstance(value, str):
        return "str" in options or any(o.startswith("Literal") for o in options)
    if isinstance(value, list):
        return any(o.startswith(("tuple", "list")) for o in options)
    return False
