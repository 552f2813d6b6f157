"""`prhea report`: the paper's tables and training curves from an experiment directory."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from prhea.config import default_budget
from prhea.experiment import duration_text, read_results, saved_budget, training_progress
from prhea.files import atomic_write_bytes, save_png
from prhea.grid import PPO_BUDGET, Grid, grid_from_json, jobs_of
from prhea.sim.userenv import resolve_env_kwargs

# The paper's numbers (its -v2 tasks, Tables I and II), for reference beside ours. The
# paper's PPO2 is OpenAI Baselines' published result at 1M env steps; prhea's PPO column is
# Stable-Baselines3's PPO with the Zoo's hyperparameters, run by the grid (`prhea.ppo`).
PAPER = {
    "RHEA H=20": {
        "Ant-v5": "4891 +- 75", "HalfCheetah-v5": "6857 +- 379", "Hopper-v5": "285 +- 14",
        "Humanoid-v5": "716 +- 113", "InvertedPendulum-v5": "321 +- 257",
        "InvertedDoublePendulum-v5": "607 +- 118", "Swimmer-v5": "43 +- 2",
        "Walker2d-v5": "182 +- 39",
    },
    "RHEA H=50": {
        "Ant-v5": "2681 +- 299", "HalfCheetah-v5": "17586 +- 1481", "Hopper-v5": "439 +- 82",
        "Humanoid-v5": "2135 +- 1064", "InvertedPendulum-v5": "1000 +- 0",
        "InvertedDoublePendulum-v5": "3056 +- 1828", "Swimmer-v5": "52 +- 4",
        "Walker2d-v5": "1089 +- 560",
    },
    "PPO2": {
        "Ant-v5": "897 +- 315", "HalfCheetah-v5": "1669 +- 438", "Hopper-v5": "2316 +- 796",
        "Humanoid-v5": "615 +- 110", "InvertedPendulum-v5": "809 +- 88",
        "InvertedDoublePendulum-v5": "7103 +- 1567", "Swimmer-v5": "111 +- 3",
        "Walker2d-v5": "3425 +- 768",
    },
    "p-RHEA H=20": {
        "Ant-v5": "3229 +- 202", "HalfCheetah-v5": "3162 +- 411", "Hopper-v5": "2795 +- 727",
        "Humanoid-v5": "4531 +- 878", "InvertedPendulum-v5": "1000 +- 0",
        "InvertedDoublePendulum-v5": "9344 +- 3", "Swimmer-v5": "138 +- 4",
        "Walker2d-v5": "3901 +- 639",
    },
}  # fmt: skip

# RL Baselines3 Zoo's published PPO results (its benchmark.md: one trained agent per task,
# 1M env steps, the deterministic policy, the -v3 tasks), beside ours and the paper's PPO2.
ZOO_PPO = {
    "Ant-v5": "1327 +- 452", "HalfCheetah-v5": "5819 +- 664", "Hopper-v5": "2410 +- 10",
    "Swimmer-v5": "282 +- 10", "Walker2d-v5": "3479 +- 822",
}  # fmt: skip

# Which of a grid's algorithms is which column of the paper's: (kind, horizon, generations).
PAPER_SETTINGS = {
    ("rhea", 20, 20): "RHEA H=20",
    ("rhea", 50, 50): "RHEA H=50",
    ("prhea", 20, 5): "p-RHEA H=20",
}
PAPER_TABLES = (
    ("Table I: RHEA with different horizons", ("RHEA H=20", "RHEA H=50")),
    ("Table II: p-RHEA and two comparison algorithms", ("RHEA H=50", "PPO2", "p-RHEA H=20")),
)


class ReportError(ValueError):
    """An experiment directory without results."""


# what the report reads of a job's results.json, and of each of its episodes
RESULT_KEYS = ("task", "algo", "kind", "seed")
EPISODE_KEYS = ("return", "length", "sim_steps")


def load_results(experiment: Path) -> list[dict]:
    """Finished jobs' results, in the grid's order of tasks, algorithms and seeds, and only
    the grid's jobs where it is known (`grid.json`): a directory of a job since removed from
    the grid does not count."""
    results = [
        read_results(p, RESULT_KEYS, EPISODE_KEYS)
        for p in sorted(experiment.glob("*/*/seed*/results.json"))
    ]
    grid = load_grid_json(experiment)
    if grid is not None:
        keys = [job.key for job in jobs_of(grid)]
        place = {key: i for i, key in enumerate(keys)}
        results = [r for r in results if _key(r) in place]
        results.sort(key=lambda r: place[_key(r)])
    if not results:
        if not Path(experiment).is_dir():
            what = "is a file" if Path(experiment).exists() else "does not exist"
            raise ReportError(f"{experiment} {what}; give an experiment directory")
        unfinished = unfinished_jobs(experiment)
        if unfinished:  # a grid that has run, none of whose jobs has finished yet
            played = sum(len(job["episodes_done"]) for job in unfinished)
            raise ReportError(
                f"{experiment} holds no finished job yet: its {len(unfinished)} jobs have "
                f"played {played} evaluation episode{'s' * (played != 1)} so far; a report "
                "needs one job finished (`prhea experiment GRID --status` shows where they "
                "stand)"
            )
        raise ReportError(f"{experiment} holds no finished jobs (no */*/seed*/results.json)")
    return results


def _key(result: dict) -> str:
    return f"{result['task']}/{result['algo']}/seed{result['seed']}"


def load_grid_json(experiment: Path) -> Grid | None:
    path = experiment / "grid.json"
    return grid_from_json(json.loads(path.read_text())) if path.exists() else None


def grid_order(experiment: Path) -> tuple[list[str], list[str]] | None:
    """The grid's tasks and algorithm names in its file's order (from `grid.json`)."""
    grid = load_grid_json(experiment)
    return None if grid is None else (list(grid.tasks), [a.name for a in grid.algos])


def unfinished_jobs(experiment: Path) -> list[dict]:
    """The settings of the grid's jobs (its `grid.json`) that have no results yet, each with
    `episodes_done`: the summaries of the evaluation episodes it has finished so far."""
    grid = load_grid_json(experiment)
    if grid is None:
        return []
    return [
        {**job.settings(), "episodes_done": _episodes_done(experiment / job.key, job.episodes)}
        for job in jobs_of(grid)
        if not (experiment / job.key / "results.json").exists()
    ]


def _episodes_done(folder: Path, episodes: int) -> list[dict]:
    """The summaries of a job's finished evaluation episodes (`episodes/episodeI.json`, the
    last file an episode writes), up to its first missing one."""
    done = []
    for i in range(episodes):
        path = folder / "episodes" / f"episode{i}.json"
        try:
            done.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            break
    return done


def _so_far(waiting: list[dict]) -> str:
    """What a cell's unfinished jobs have played: '3 of 5 episodes so far: m +- s' ('' if
    nothing)."""
    done = [e["return"] for u in waiting for e in u.get("episodes_done", [])]
    if not done:
        return ""
    total = sum(u["episodes"] for u in waiting)
    score = f"{done[0]:.1f}" if len(done) == 1 else f"{np.mean(done):.1f} +- {np.std(done):.1f}"
    return f"{len(done)} of {total} episodes so far: {score}"


def paper_column(result: dict) -> str | None:
    """The paper's column whose planner settings a job plays with, if any: the kind,
    horizon and generations, over full-length episodes. (p-RHEA's training budget may still
    differ from the paper's; `tables` says so in the cell.)"""
    if any(result.get(key) for key in ("planner", "train", "env_kwargs")):
        return None  # another optimiser, training or env (an xml_file, ...) than the paper's
    if result.get("max_steps") is not None:
        return None  # cut episodes
    if result["kind"] == "ppo":
        return "PPO2" if result.get("budget") == PPO_BUDGET else None
    return PAPER_SETTINGS.get((result["kind"], result["horizon"], result["generations"]))


def _runs(results: list[dict], task: str, algo: str | None) -> list[dict]:
    """The jobs of `results` that ran `algo` on `task`, one per seed."""
    return [r for r in results if r["task"] == task and r["algo"] == algo]


def _returns(runs: list[dict]) -> np.ndarray:
    """The returns of all evaluation episodes of `runs`."""
    return np.array([e["return"] for r in runs for e in r["episodes"]])


def _cell(runs: list[dict]) -> str:
    """mean +- std over all evaluation episodes of all seeds."""
    if not runs:
        return "not in this grid"
    scores = _returns(runs)
    return (
        f"{scores.mean():.1f} +- {scores.std():.1f} "
        f"({_count(len(runs), 'seed')}, {_count(scores.size, 'episode')})"
    )


def _other_settings(jobs: list[dict], task: str, column: str) -> list[str]:
    """The algorithms of `jobs` on `task` of the kind of the paper's `column` but with other
    settings (RHEA at H = 5, PPO at another budget, ...)."""
    kinds = {col: kind for (kind, _, _), col in PAPER_SETTINGS.items()} | {"PPO2": "ppo"}
    algos = [
        j["algo"]
        for j in jobs
        if j["task"] == task and j["kind"] == kinds.get(column) and paper_column(j) is None
    ]
    return list(dict.fromkeys(algos))


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("s" if n != 1 else "")


def tables(
    results: list[dict],
    budgets: dict[tuple[str, str], list[int]] | None = None,
    unfinished: list[dict] | None = None,
    order: tuple[list[str], list[str]] | None = None,
) -> str:
    """Markdown: Tables I and II in the paper's layout (one row per task of the grid; ours
    beside the paper's for each of its columns, from the grid's first algorithm with those
    settings), then every algorithm of the grid. `budgets[(task, algo)]` is the training
    budget of p-RHEA runs; where it is not the paper's, the cell says so. `unfinished` are
    the settings of the grid's jobs without results; a cell counts those it still waits for."""
    budgets, unfinished = budgets or {}, unfinished or []
    tasks = list(dict.fromkeys([r["task"] for r in results] + [u["task"] for u in unfinished]))
    algos = list(dict.fromkeys([r["algo"] for r in results] + [u["algo"] for u in unfinished]))
    if order is not None:  # the grid's order of tasks and algorithms
        tasks.sort(key=lambda t: order[0].index(t) if t in order[0] else len(order[0]))
        algos.sort(key=lambda a: order[1].index(a) if a in order[1] else len(order[1]))
    column_algo = {}  # the paper's column -> the grid's first algorithm with its settings
    for r in results + unfinished:
        column_algo.setdefault(paper_column(r), r["algo"])

    def cell(task: str, algo: str | None) -> str:
        runs = _runs(results, task, algo)
        pending = _runs(unfinished, task, algo)
        waiting = len(pending)
        so_far = _so_far(pending)
        if not runs:
            if not waiting:
                return _cell(runs)
            detail = _count(waiting, "job") + (f"; {so_far}" if so_far else "")
            return f"not finished yet ({detail})"
        if not waiting:
            return _cell(runs)
        return (
            _cell(runs)
            + f"; {_count(waiting, 'more job')} not finished"
            + (f" ({so_far})" if so_far else "")
        )

    sections = []
    for title, columns in PAPER_TABLES:
        lines = [
            f"## {title}",
            "",
            "| task | " + " | ".join(f"{c} (ours) | {c} (paper)" for c in columns) + " |",
            "|---|" + "---|---|" * len(columns),
        ]
        for task in tasks:
            cells = []
            for column in columns:
                algo = column_algo.get(column)
                runs = _runs(results, task, algo)
                ours = cell(task, algo)
                if algo is None and (others := _other_settings(results + unfinished, task, column)):
                    ours = f"not the paper's settings (this grid's {', '.join(others)})"
                trained, paper = budgets.get((task, algo), []), default_budget(task)
                if runs and trained and trained != [paper]:
                    ours += f"; trained {_millions(trained)} steps, the paper {_millions([paper])}"
                cells.append(f"{ours} | {PAPER[column].get(task, '-')}")
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        if "PPO2" in columns and column_algo.get("PPO2"):
            zoo = [f"{t} {ZOO_PPO[t]}" for t in tasks if t in ZOO_PPO]
            if zoo:
                lines += [
                    "",
                    "RL Baselines3 Zoo's published PPO (one agent per task, 1M steps, -v3): "
                    + ", ".join(zoo)
                    + ".",
                ]
        sections.append("\n".join(lines))
    # a paper column beside the algorithms that fill one of the paper's columns only
    beside = {algo for column, algo in column_algo.items() if column is not None}
    lines = [
        "## Every algorithm of this grid",
        "",
        "| task | " + " | ".join(f"{a} | paper" if a in beside else a for a in algos) + " |",
        "|---|" + "".join("---|---|" if a in beside else "---|" for a in algos),
    ]
    for task in tasks:
        cells = []
        for algo in algos:
            runs = _runs(results, task, algo) or _runs(unfinished, task, algo)
            ours = cell(task, algo) if runs else "-"
            if algo not in beside:
                cells.append(ours)
                continue
            column = paper_column(runs[0]) if runs else None
            paper = PAPER[column].get(task, "-") if column and column_algo[column] == algo else "-"
            cells.append(f"{ours} | {paper}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    sections.append("\n".join(lines))
    settings = "; ".join(
        _settings(a, r) for a, r in {r["algo"]: r for r in unfinished + results}.items()
    )
    note = (
        "Mean +- std over all evaluation episodes of all training seeds. The paper's numbers "
        "are for the -v2 tasks, over 5 runs (Table I) and 25 runs (Table II). A paper column "
        "shows ours where we played with its settings (kind, H, NG, full-length episodes); "
        f"a p-RHEA cell says when our training budget was not the paper's. Settings: {settings}."
    )
    return "\n\n".join([note, *sections]) + "\n"


def steps_per_action(runs: list[dict]) -> float:
    """Simulator steps spent planning per executed action, over all episodes of `runs` (0
    for a policy that does not plan, such as PPO)."""
    steps = sum(e["sim_steps"] for r in runs for e in r["episodes"])
    actions = sum(e["length"] for r in runs for e in r["episodes"])
    return steps / max(actions, 1)


def budget_tables(
    results: list[dict],
    unfinished: list[dict] | None = None,
    order: tuple[list[str], list[str]] | None = None,
) -> str:
    """Markdown: per task, every algorithm of the grid with its return (mean +- std over all
    evaluation episodes of all seeds), the simulator steps it spent per executed action,
    its mean episode length and the wall time of an episode, best return first."""
    unfinished = unfinished or []
    tasks = list(dict.fromkeys([r["task"] for r in results] + [u["task"] for u in unfinished]))
    if order is not None:
        tasks.sort(key=lambda t: order[0].index(t) if t in order[0] else len(order[0]))
    sections = [
        "## Return against simulator budget",
        "",
        "Per task, every algorithm, best mean return first. Simulator steps per executed "
        "action: the steps the planner simulated over all episodes, divided by the actions "
        "the env executed (0 for a policy that does not plan; budget.png draws it at 1).",
    ]
    for task in tasks:
        rows = []
        algos = dict.fromkeys(r["algo"] for r in results + unfinished if r["task"] == task)
        for algo in algos:
            runs = _runs(results, task, algo)
            waiting = len(_runs(unfinished, task, algo))
            setting = _settings(algo, (runs or _runs(unfinished, task, algo))[0])
            setting = setting.removeprefix(f"{algo}: ")
            if not runs:
                so_far = _so_far(_runs(unfinished, task, algo))
                text = f"not finished yet ({so_far})" if so_far else "not finished yet"
                rows.append((-math.inf, f"| {algo} | {setting} | {text} | - | - | - |"))
                continue
            returns = _returns(runs)
            episodes = [e for r in runs for e in r["episodes"]]
            length = np.mean([e["length"] for e in episodes])
            wall = np.mean([e.get("wall_s", 0.0) for e in episodes])
            more = f"; {_count(waiting, 'more job')} not finished" if waiting else ""
            rows.append(
                (
                    float(returns.mean()),
                    f"| {algo} | {setting} | {returns.mean():.1f} +- {returns.std():.1f} "
                    f"({_count(len(runs), 'seed')}, {_count(returns.size, 'episode')}{more}) "
                    f"| {steps_per_action(runs):,.0f} | {length:.4g} | {_wall(wall)} |",
                )
            )
        rows.sort(key=lambda row: -row[0])
        sections += [
            "",
            f"### {task}",
            "",
            "| algorithm | settings | return | simulator steps per executed action "
            "| episode length | wall s per episode |",
            "|---|---|---|---|---|---|",
            *[line for _, line in rows],
        ]
    return "\n".join(sections) + "\n"


def _wall(seconds: float) -> str:
    """Wall seconds of an episode, to three figures below 100 s (1.5 and 1.4 s would both
    read 1 as whole seconds)."""
    return f"{seconds:,.0f}" if seconds >= 100 else f"{seconds:.3g}"


SUMMARY_COLUMNS = (
    "task", "algo", "kind", "horizon", "generations", "settings", "seeds", "episodes",
    "return_mean", "return_std", "sim_steps_per_action", "episode_length", "wall_s_per_episode",
)  # fmt: skip


def summary_csv(results: list[dict]) -> str:
    """The finished jobs as CSV for a reader's own analysis: per task and algorithm, the
    settings, the seeds and episodes, the return (mean, std over all episodes), the
    simulator steps per executed action, the mean episode length and wall seconds."""
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for task in dict.fromkeys(r["task"] for r in results):
        for algo in dict.fromkeys(r["algo"] for r in results if r["task"] == task):
            runs = _runs(results, task, algo)
            returns = _returns(runs)
            episodes = [e for r in runs for e in r["episodes"]]
            wall = np.mean([e.get("wall_s", 0.0) for e in episodes])
            first = runs[0]
            writer.writerow(
                {
                    "task": task,
                    "algo": algo,
                    "kind": first["kind"],
                    "horizon": first.get("horizon", ""),
                    "generations": first.get("generations", ""),
                    "settings": _settings(algo, first).removeprefix(f"{algo}: "),
                    "seeds": " ".join(str(r["seed"]) for r in runs),
                    "episodes": returns.size,
                    "return_mean": f"{returns.mean():.6g}",
                    "return_std": f"{returns.std():.6g}",
                    "sim_steps_per_action": f"{steps_per_action(runs):.6g}",
                    "episode_length": f"{np.mean([e['length'] for e in episodes]):.6g}",
                    "wall_s_per_episode": f"{wall:.6g}",
                }
            )
    return buffer.getvalue()


def budget_figure(results: list[dict], out: Path) -> None:
    """Return against simulator steps per executed action: per task, one point per
    algorithm (mean +- std over its evaluation episodes), x on a log scale where the
    budgets span a factor of 10 or more."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in results))
    algos = list(dict.fromkeys(r["algo"] for r in results))
    markers = "osD^vP*Xhp<>"
    fig, axes = _panels(plt, len(tasks), (5.5, 4))
    for ax, task in zip(axes, tasks, strict=True):
        xs = []
        for i, algo in enumerate(algos):
            runs = _runs(results, task, algo)
            if not runs:
                continue
            returns = _returns(runs)
            x = max(steps_per_action(runs), 1.0)  # a policy (0 steps) sits at the left edge
            xs.append(x)
            ax.errorbar(
                x, returns.mean(), yerr=returns.std(), fmt=markers[i // 10 % len(markers)],
                color=f"C{i % 10}", capsize=3, ms=6, label=algo,
            )  # fmt: skip
        if max(xs) >= 10 * min(xs):
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        else:  # budgets close together: a few ticks, whose labels do not run into each other
            ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
        ax.xaxis.set_major_formatter(
            matplotlib.ticker.FuncFormatter(
                lambda x, pos, ax=ax: _tick_label(x, ax.xaxis.get_majorticklocs(), ax.get_xlim())
            )
        )
        if len(set(xs)) == 1:  # one budget: one tick, not several labelled alike
            ax.set_xticks(xs)
        ax.set_title(task)
        ax.set_xlabel("simulator steps per executed action (a policy that does not plan: 1)")
        ax.set_ylabel("episode return (env reward)")
        ax.grid(alpha=0.3, which="both")
    handles: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    fig.legend(list(handles.values()), list(handles), loc="outside right upper", fontsize="small")
    save_png(fig, out)


def _tick_label(x: float, ticks: np.ndarray, view: tuple[float, float]) -> str:
    """`x` with thousands separators and as many decimals as tell apart the `ticks` within
    the axis' `view` (budgets of 119.25 and 120 steps per action put ticks 0.1 apart, which
    whole numbers label alike)."""
    ticks = np.asarray(ticks, dtype=float)
    ticks = ticks[(ticks >= min(view)) & (ticks <= max(view))]
    steps = np.diff(np.sort(ticks))
    steps = steps[steps > 0]
    decimals = 0 if not steps.size else max(0, math.ceil(-math.log10(steps.min()) - 1e-9))
    return f"{x:,.{decimals}f}"


def _settings(algo: str, result: dict) -> str:
    if result["kind"] == "ppo":
        steps = _millions([result.get("budget", PPO_BUDGET)])
        return f"{algo}: PPO (Stable-Baselines3, the Zoo's hyperparameters) for {steps} env steps"
    text = f"{algo}: {result['kind']} H={result['horizon']} NG={result['generations']}"
    extra = {
        **result.get("planner", {}),
        **{f"train.{k}": v for k, v in result.get("train", {}).items()},
    }
    return text + "".join(f" {k}={v}" for k, v in extra.items())


def job_time(experiment: Path, results: list[dict]) -> tuple[float, float]:
    """Seconds the finished jobs spent training (each run's last progress row, summed over
    resumes) and playing their evaluation episodes, summed over the jobs."""
    training = sum(_training_wall(_run_dir(experiment, r) / "train") for r in results)
    playing = sum(e.get("wall_s", 0.0) for r in results for e in r["episodes"])
    return training, playing


def _training_wall(run_dir: Path) -> float:
    """A training's wall seconds: what PPO's weights record (its last progress row is its
    last finished training episode, before the rollouts and updates after it), else the
    last progress row's (p-RHEA's rows end where the training does)."""
    from prhea.checkpoint import CheckpointError, read_header
    from prhea.ppo import FILENAME

    if (run_dir / FILENAME).is_file():
        try:
            wall = read_header(run_dir / FILENAME).get("wall_s")
        except CheckpointError:
            wall = None
        if isinstance(wall, int | float):
            return float(wall)
    return training_progress(run_dir)[1]


def job_time_table(
    experiment: Path, results: list[dict], order: tuple[list[str], list[str]] | None = None
) -> str:
    """Markdown: the job time (training plus evaluation episodes, summed over seeds) of each
    task and algorithm of the finished jobs, with each algorithm's total."""
    tasks = list(dict.fromkeys(r["task"] for r in results))
    algos = list(dict.fromkeys(r["algo"] for r in results))
    if order is not None:
        tasks.sort(key=lambda t: order[0].index(t) if t in order[0] else len(order[0]))
        algos.sort(key=lambda a: order[1].index(a) if a in order[1] else len(order[1]))

    times = {_key(r): job_time(experiment, [r]) for r in results}  # each run's files once

    def cell(runs: list[dict]) -> str:
        if not runs:
            return "-"
        training = sum(times[_key(r)][0] for r in runs)
        playing = sum(times[_key(r)][1] for r in runs)
        text = duration_text(training + playing)
        if training:
            text += f" ({duration_text(training)} training)"
        return f"{text}, {_count(len(runs), 'job')}"

    lines = [
        "## Job time",
        "",
        "Per task and algorithm, the finished jobs' training and evaluation episodes, summed "
        "over seeds, as they ran (a grid runs several jobs at once).",
        "",
        "| task | " + " | ".join(algos) + " |",
        "|---|" + "---|" * len(algos),
    ]
    for task in tasks:
        lines.append(
            f"| {task} | " + " | ".join(cell(_runs(results, task, a)) for a in algos) + " |"
        )
    totals = [cell([r for r in results if r["algo"] == a]) for a in algos]
    lines.append("| **all tasks** | " + " | ".join(totals) + " |")
    return "\n".join(lines) + "\n"


def training_budgets(experiment: Path, results: list[dict]) -> dict[tuple[str, str], list[int]]:
    """The training budgets (simulator steps) of the finished jobs' runs, per (task, algo)."""
    budgets: dict[tuple[str, str], set[int]] = {}
    for r in results:
        if r["kind"] != "prhea":
            continue
        budget = saved_budget(_run_dir(experiment, r))
        if budget is not None:
            budgets.setdefault((r["task"], r["algo"]), set()).add(budget)
    return {key: sorted(b) for key, b in budgets.items()}


def _millions(steps: list[int]) -> str:
    return "/".join(f"{b / 1e6:g}M" for b in steps)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def never_learned(experiment: Path, results: list[dict]) -> list[str]:
    """The p-RHEA jobs of `results` whose training made no update (no progress row records
    a loss: the budget ran out before replay_start samples), as TASK/ALGO/seedN."""
    from prhea.train import learning_start

    unlearned = []
    for r in results:
        progress = _run_dir(experiment, r) / "train" / "progress.csv"
        if r.get("kind") != "prhea" or not progress.exists():
            continue
        with progress.open() as f:
            if learning_start(list(csv.DictReader(f))) is None:
                unlearned.append(_key(r))
    return unlearned


def _run_dir(experiment: Path, result: dict) -> Path:
    return experiment / result["task"] / result["algo"] / f"seed{result['seed']}"


def _panels(plt: Any, n: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
    """A figure of `n` panels of `size` inches, one per task: 2 x 2 for four, else rows of
    up to three. Returns the figure and its `n` axes (the grid's spare cells are hidden)."""
    ncols = 2 if n == 4 else min(n, 3)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(size[0] * ncols, size[1] * nrows),
        squeeze=False,
        layout="constrained",
    )
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def curves(experiment: Path, results: list[dict], out: Path) -> bool:
    """Figure 2: training score against simulator steps of the finished p-RHEA jobs, one
    panel per task: each seed's episodes, and per algorithm the mean and std over seeds
    where every seed has episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {}
    for r in results:
        if r["kind"] != "prhea":  # PPO's curve counts env steps, not simulator steps
            continue
        path = _run_dir(experiment, r) / "train" / "progress.csv"
        rows = _read_csv(path) if path.exists() else []
        if rows:
            x = np.array([float(row["sim_steps"]) for row in rows])
            y = np.array([float(row["score"]) for row in rows])
            runs.setdefault(r["task"], {}).setdefault(r["algo"], []).append((x, y))
    if not runs:
        return False
    fig, axes = _panels(plt, len(runs), (5.5, 4))
    for ax, (task, by_algo) in zip(axes, runs.items(), strict=True):
        for i, (algo, series) in enumerate(by_algo.items()):
            for j, (x, y) in enumerate(series):  # every seed's episodes, all of them
                label = f"{algo}, {'each seed' if len(series) > 1 else '1 seed'}"
                ax.plot(
                    x / 1e6, y, color=f"C{i}", lw=0.8, alpha=0.4 if len(series) > 1 else 1,
                    marker="." if len(x) < 30 else None, label=label if j == 0 else None,
                )  # fmt: skip
            # the mean covers the steps where every seed has episodes, and no more
            start, end = max(x[0] for x, _ in series), min(x[-1] for x, _ in series)
            if len(series) < 2 or end <= start:
                continue
            grid = np.linspace(start, end, 100)
            curves_ = np.array([np.interp(grid, x, y) for x, y in series])
            mean, std = curves_.mean(0), curves_.std(0)
            seeds = _count(len(series), "seed")
            ax.plot(grid / 1e6, mean, color=f"C{i}", lw=2, label=f"{algo}, mean of {seeds}")
            ax.fill_between(
                grid / 1e6, mean - std, mean + std, color=f"C{i}", alpha=0.2, label="+- 1 std"
            )
        ax.set_title(f"{task}: p-RHEA training")
        ax.set_xlabel("simulator steps (millions)")
        ax.set_ylabel("training episode score (env reward)")
        ax.grid(alpha=0.3)
        ax.legend()
    save_png(fig, out)
    return True


def _paper_score(text: str) -> tuple[float, float]:
    mean, std = text.split(" +- ")
    return float(mean), float(std)


def scores(
    results: list[dict],
    out: Path,
    grid_algos: list[str] | None = None,
    unfinished: list[dict] | None = None,
) -> None:
    """The tables as a figure: per task, each algorithm's mean +- std over its evaluation
    episodes, and the paper's number where the settings match its column. With the grid's
    algorithms `grid_algos`, each keeps its place and colour from one report to the next;
    the place of one whose jobs are `unfinished` (`unfinished_jobs`) says so, beside the
    paper's number where it has one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in results))
    algos = list(dict.fromkeys([*(grid_algos or []), *(r["algo"] for r in results)]))
    fig, axes = _panels(plt, len(tasks), (max(4.5, 0.75 * len(algos) + 1.5), 3.6))
    drawn_paper = False
    for ax, task in zip(axes, tasks, strict=True):
        for i, algo in enumerate(algos):
            runs = _runs(results, task, algo)
            if runs:
                returns = _returns(runs)
                ax.bar(i - 0.1, returns.mean(), 0.5, yerr=returns.std(), color=f"C{i}", capsize=4)
            else:
                runs = _runs(unfinished or [], task, algo)
                if not runs:
                    continue  # not in the grid for this task
                ax.text(
                    i - 0.1, 0.03, "not finished", rotation=90, ha="center", va="bottom",
                    color=f"C{i}", fontsize="small", transform=ax.get_xaxis_transform(),
                )  # fmt: skip
            column = paper_column(runs[0])
            if column and task in PAPER[column]:
                mean, std = _paper_score(PAPER[column][task])
                ax.errorbar(i + 0.3, mean, yerr=std, fmt="kD", ms=5, capsize=3)
                drawn_paper = True
        slanted = len(algos) > 3 or max(map(len, algos)) > 10  # long names would overlap
        ax.set_xticks(
            range(len(algos)),
            algos,
            rotation=30 if slanted else 0,
            ha="right" if slanted else "center",
        )
        ax.set_xlim(-0.6, len(algos) - 0.4)
        ax.set_title(f"{task}: evaluation return")
        ax.set_ylabel("episode return (env reward)")
        ax.grid(alpha=0.3, axis="y")
    handles = [
        matplotlib.patches.Patch(color="0.6", label="ours: mean +- std over all episodes"),
        matplotlib.lines.Line2D(
            [], [], color="k", marker="D", ls="none", label="paper (-v2), same settings"
        ),
    ][: 2 if drawn_paper else 1]  # no paper marker where no setting is the paper's
    fig.legend(handles=handles, loc="outside lower center", ncols=2)
    save_png(fig, out)


def _first_episode(experiment: Path, result: dict) -> Path:
    return _run_dir(experiment, result) / "episodes" / "episode0.npz"


def _episode_arrays(path: Path, *names: str) -> list[np.ndarray]:
    """The arrays `names` of a saved evaluation episode; a file that cannot be read back is
    a ReportError that says how to play the episode again."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return [f[name] for name in names]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise ReportError(
            f"{path} is unreadable ({type(exc).__name__}: {exc}); delete it, "
            f"{path.with_suffix('.json').name} beside it and {path.parents[1] / 'results.json'}"
            ", and rerun the grid: it plays that episode again"
        ) from None


def reward_trace(experiment: Path, results: list[dict], task: str, out: Path) -> bool:
    """Figure 3: per-step reward x 10 and cumulative reward over one episode of `task`, one
    panel per algorithm (the first seed's first evaluation episode)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    firsts = {}
    for r in results:
        path = _first_episode(experiment, r)
        if r["task"] == task and r["algo"] not in firsts and path.exists():
            firsts[r["algo"]] = path
    if not firsts:
        return False
    fig, axes = plt.subplots(
        len(firsts), 1, figsize=(8, 3 * len(firsts)), squeeze=False, sharex=True, sharey=True
    )  # one scale, so that the algorithms compare at a glance
    for ax, (algo, path) in zip(axes[:, 0], firsts.items(), strict=True):
        (rewards,) = _episode_arrays(path, "rewards")
        steps = np.arange(1, len(rewards) + 1)
        ax.plot(steps, 10 * rewards, color="tab:blue", lw=0.8, label="reward per step x 10")
        ax.plot(steps, np.cumsum(rewards), color="tab:red", label="cumulative reward")
        ax.set_title(f"{task}: {algo}, one evaluation episode")
        ax.set_ylabel("reward (env units)")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[-1, 0].set_xlabel("env step")  # the panels share the x-axis
    fig.tight_layout()
    save_png(fig, out)
    return True


Progress = Callable[[int, int, str], None]  # (done, total, what is being done)
VIDEO_SOURCES = "sources.json"  # in the videos folder: each video's trajectory hash and size


def videos(
    experiment: Path,
    results: list[dict],
    out: Path,
    size: tuple[int, int] = (320, 240),
    progress: Progress | None = None,
) -> list[Path]:
    """One MP4 per task and algorithm in `out`: its first evaluation episode, replayed from
    the saved actions (exact, so no planning) and rendered offscreen. A video already
    made from the same trajectory at the same size is kept (`VIDEO_SOURCES` records each
    one's source), so that a rerun renders only the new ones. `progress(done, total,
    name)` is told of each video as it is done."""
    import gymnasium as gym

    from prhea.play import VideoRecorder

    sources_path = out / VIDEO_SOURCES
    try:
        sources = json.loads(sources_path.read_text())
    except (OSError, ValueError):
        sources = {}
    if not isinstance(sources, dict):
        sources = {}
    firsts: dict[tuple[str, str], tuple[dict, Path]] = {}
    for r in results:
        path = _first_episode(experiment, r)
        if (r["task"], r["algo"]) not in firsts and path.exists():
            firsts[(r["task"], r["algo"])] = (r, path)
    written = []
    for r, path in firsts.values():
        if progress is not None:
            progress(len(written), len(firsts), f"{r['task']} {r['algo']}")
        target = out / f"{r['task']}-{r['algo']}.mp4"
        source = f"{hashlib.sha256(path.read_bytes()).hexdigest()} {size[0]}x{size[1]}"
        if target.exists() and sources.get(target.name) == source:
            written.append(target)
            continue
        sources.pop(target.name, None)
        actions, seed = _episode_arrays(path, "actions", "seed")
        seed = int(seed)
        env = gym.make(  # the job's env (its model file, frame skip)
            r["task"],
            render_mode="rgb_array",
            width=size[0],
            height=size[1],
            **resolve_env_kwargs(r.get("env_kwargs") or {}),
        )
        env.reset(seed=seed)
        recorder = VideoRecorder(env, target)
        ok = False
        try:
            recorder()
            for action in actions:
                env.step(action)
                recorder()
            ok = True
        finally:
            recorder.close(keep=ok)
            env.close()
        written.append(target)
        sources[target.name] = source
        atomic_write_bytes(sources_path, json.dumps(sources, indent=1, sort_keys=True).encode())
    if progress is not None and firsts:
        progress(len(written), len(firsts), "done")
    return written


def write_report(
    experiment: Path,
    trace_task: str | None = None,
    with_videos: bool = True,
    out: Path | None = None,
    progress: Progress | None = None,
) -> list[Path]:
    """Write the report of `experiment` into `out` (default: the experiment directory).
    Figure 3 traces `trace_task` (None: Swimmer-v5, the paper's, or the first task of the
    results if they lack it); `progress` is told of each video (see `videos`)."""
    experiment = Path(experiment)
    results = load_results(experiment)
    tasks = list(dict.fromkeys(r["task"] for r in results))
    if trace_task is not None and trace_task not in tasks:
        raise ReportError(
            f"--trace-task {trace_task}: no finished job of {experiment} played it "
            f"(its tasks: {', '.join(tasks)})"
        )
    out = experiment if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "tables.md"]
    training, playing = job_time(experiment, results)
    cost = (
        f"Job time, summed over the {len(results)} finished job{'s' * (len(results) != 1)} "
        f"(a grid runs several at once): training {duration_text(training)}, evaluation episodes "
        f"{duration_text(playing)}, in all {duration_text(training + playing)}.\n"
    )
    budgets = training_budgets(experiment, results)
    if budgets:
        listed = ", ".join(f"{task} ({algo}) {_millions(b)}" for (task, algo), b in budgets.items())
        cost = (
            f"p-RHEA trained for {listed} simulator steps (the paper: 10M, and 50M for Ant, "
            f"HalfCheetah, Humanoid and Swimmer).\n\n" + cost
        )
    unfinished = unfinished_jobs(experiment)
    order = grid_order(experiment)
    text = "# Results\n\n"
    # a comparison of planners (every algorithm sets its own) has no cell in the paper's
    if not all(r.get("planner") for r in results + unfinished):
        text += tables(results, budgets, unfinished, order) + "\n"
    text += budget_tables(results, unfinished, order)
    text += "\n![Return against simulator steps per executed action](budget.png)\n"
    text += "\n" + job_time_table(experiment, results, order)
    text += "\n" + cost
    unlearned = never_learned(experiment, results)
    if unlearned:
        many = len(unlearned) > 1
        text += (
            f"\nNever learned: {', '.join(unlearned)}. "
            f"{'Their trainings' if many else 'Its training'} ended before the replay buffer "
            f"held replay_start samples, so {'they' if many else 'it'} played with "
            f"{'their' if many else 'its'} initial networks.\n"
        )
    atomic_write_bytes(written[0], text.encode())
    atomic_write_bytes(out / "summary.csv", summary_csv(results).encode())
    written.append(out / "summary.csv")
    scores(results, out / "scores.png", order[1] if order is not None else None, unfinished)
    written.append(out / "scores.png")
    budget_figure(results, out / "budget.png")
    written.append(out / "budget.png")
    if curves(experiment, results, out / "curves.png"):
        written.append(out / "curves.png")
    task = trace_task or ("Swimmer-v5" if "Swimmer-v5" in tasks else tasks[0])
    if reward_trace(experiment, results, task, out / "reward_trace.png"):
        written.append(out / "reward_trace.png")
    if with_videos:
        from prhea.play import NoRenderingError

        try:
            made = videos(experiment, results, out / "videos", progress=progress)
            written += made
            _remove_stale_videos(out / "videos", made)
        except NoRenderingError as exc:
            print(f"prhea: videos skipped: {exc}", file=sys.stderr)
    for name in FIGURES:  # a figure of an earlier report that this one did not draw
        if out / name not in written:
            (out / name).unlink(missing_ok=True)
    return written


# The figures a report may draw; one that a report into the same folder does not draw
# (no p-RHEA job, say) is removed, so that no file there describes another experiment
FIGURES = ("scores.png", "budget.png", "curves.png", "reward_trace.png")


def _remove_stale_videos(folder: Path, made: list[Path]) -> None:
    """Remove the videos that an earlier report rendered into `folder` (those its
    `VIDEO_SOURCES` lists) and this one did not: a job or algorithm gone, or another
    experiment's report in the same folder."""
    sources_path = folder / VIDEO_SOURCES
    try:
        sources = json.loads(sources_path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(sources, dict):
        return
    kept = {path.name for path in made}
    stale = [name for name in sources if name not in kept]
    for name in stale:
        if Path(name).name == name:  # a file of the folder, never a path elsewhere
            (folder / name).unlink(missing_ok=True)
        del sources[name]
    if stale:
        atomic_write_bytes(sources_path, json.dumps(sources, indent=1, sort_keys=True).encode())
