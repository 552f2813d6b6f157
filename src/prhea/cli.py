"""The `prhea` command line: thin wrappers over play and bench."""

from __future__ import annotations

import _thread
import argparse
import ast
import contextlib
import dataclasses
import errno
import importlib
import json
import math
import os
import re
import signal
import sys
import tempfile
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from prhea import clock

# before numpy, whose BLAS starts threads: every thread made from here on inherits the
# clock's block of SIGCONT, so that the end of a stop waits for it (`prhea.clock`)
clock.start()

import numpy as np  # noqa: E402

# Offscreen rendering (videos) needs a GL backend chosen before MuJoCo loads one.
os.environ.setdefault("MUJOCO_GL", "egl")

from prhea.checkpoint import pretrained_tasks  # noqa: E402
from prhea.config import (  # noqa: E402
    LEARNERS,
    LearnerUnavailableError,
    MemoryBoundError,
    PlannerConfig,
    PlannerSettingsError,
)
from prhea.optim import OPTIMIZERS, option_fields  # noqa: E402
from prhea.optim.controls import INTERPOLATIONS  # noqa: E402
from prhea.sim.backends import BACKENDS  # noqa: E402
from prhea.sim.mujoco import MAX_THREADS, make_env  # noqa: E402
from prhea.stopping import handling, interrupts_after  # noqa: E402

if TYPE_CHECKING:
    from prhea.train import TrainConfig

SEED_MAX = 2**63 - 1  # seeds key JAX's generator and are saved as int64 (trajectories)
VIDEO_SUFFIX = ".mp4"  # the container VideoRecorder writes


class UsageError(ValueError):
    """Options that do not go together."""


class _DefaultsFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to an option's help, unless X is None/False or already said.
    A description or epilog keeps its paragraphs (blank lines) and its "- " items."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        blocks = []
        for paragraph in text.split("\n\n"):
            items = re.split(r"\n(?=- )", paragraph.strip())
            blocks.append(
                "\n".join(
                    textwrap.fill(
                        " ".join(item.split()),
                        width,
                        initial_indent=indent,
                        subsequent_indent=indent + ("  " if item.startswith("- ") else ""),
                    )
                    for item in items
                )
            )
        return "\n\n".join(blocks)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        unset = (
            default is None
            or default is False
            or (isinstance(default, tuple | list) and not default)
        )
        if unset or action.default is argparse.SUPPRESS or "(default" in text:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """Bad arguments get one line on stderr and exit status 2, never a usage dump.
    `--help` shows every option's default."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        many = [
            a.option_strings[0] for a in self._actions if a.option_strings and a.nargs in ("+", "*")
        ]
        if message.startswith("the following arguments are required") and many:
            # `--only 'Hopper-v5/*' grid.toml`: the option took the positional as its own
            names = " and ".join(many)
            message += (
                f" ({names} {'takes' if len(many) == 1 else 'take'} every word after "
                f"{'it' if len(many) == 1 else 'them'}: give the positional arguments first)"
            )
        self.exit(2, f"{self.prog}: error: {message}\n")


def _whole_float(text: str) -> int | None:
    """The integer a float literal such as 1e6 or 2.5e7 stands for; None if it is not one."""
    try:
        value = float(text)
    except ValueError:
        return None
    return int(value) if math.isfinite(value) and value == int(value) else None


def _at_least(minimum: int, maximum: int = 2**63 - 1):
    """An integer option in [minimum, maximum] (by default within int64, which numpy and
    the kernel take)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = _whole_float(text)  # 1e6, as budgets are written
            if value is None:
                raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            bound = f"between {minimum} and {maximum}" if maximum < 2**63 - 1 else f">= {minimum}"
            if value > maximum and maximum == 2**63 - 1:
                bound = f"at most {maximum}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
    return value


def _float_option(*, allow_zero: bool):
    """A finite float option, > 0 or (allow_zero) >= 0."""
    sign = ">=" if allow_zero else ">"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (value >= 0 if allow_zero else value > 0) or not value < math.inf:
            raise argparse.ArgumentTypeError(f"must be a finite number {sign} 0, got {value}")
        return value

    parse.__name__ = f"number {sign} 0"
    return parse


_positive_float = _float_option(allow_zero=False)
_non_negative_float = _float_option(allow_zero=True)


def _add_planner_options(
    parser: argparse.ArgumentParser, generations: int | None, algo: bool
) -> None:
    """The planner's options; `generations` is NG's default (None: per algorithm), `algo`
    whether the command has --algo (play) or is p-RHEA's own (train)."""
    group = parser.add_argument_group("planner (paper defaults)")
    group.add_argument(
        "--horizon", type=_at_least(1), default=20, help="planning horizon H in env steps"
    )
    group.add_argument(
        "--generations",
        type=_at_least(1),
        default=generations,
        help="optimiser generations NG per planning cycle"
        + (" (default 20 for rhea, 5 for prhea)" if generations is None else ""),
    )
    group.add_argument(
        "--population-size",
        type=_at_least(2),
        default=None,
        help="population NP (default 4 + floor(3 ln D), D = H x action dim, for every "
        "optimiser and parametrisation; iCEM's first generation)",
    )
    group.add_argument(
        "--gamma", type=_probability, default=0.99, help="discount factor of the fitness"
    )
    group.add_argument(
        "--reward-scale",
        type=_positive_float,
        default=0.1,
        help="rewards are multiplied by this in the fitness (scores stay in env units)",
    )
    group.add_argument(
        "--value-weight",
        type=_non_negative_float,
        default=None,
        help=("for --algo prhea: the" if algo else "the")
        + " weight of the value V(s_L) in a sequence's fitness "
        "(default 1, the paper's; not in the paper otherwise); 0 plans with the policy's "
        "first generation and the H-step return alone",
    )
    group.add_argument(
        "--sigma-scale",
        type=_positive_float,
        default=0.3,
        help="initial (CMA-ES, iCEM) or sampling (MPPI, ps) std as a fraction of each "
        "action's range",
    )
    _add_optimizer_options(group)
    _add_threads(group)
    _add_env_kwargs(parser)


def _number(kind: type):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {value}")
        return value

    parse.__name__ = kind.__name__
    return parse


def _add_optimizer_options(group) -> None:
    """--optimizer, the control parametrisation, and every optimiser's own settings, from
    the optimisers' configs (their ranges are checked there)."""
    group.add_argument(
        "--optimizer",
        choices=list(OPTIMIZERS),
        default="cmaes",
        help="sequence optimiser: prhea's own CMA-ES (the paper's; fast), pycma (the "
        "reference CMA-ES), icem (CEM with iCEM's colored noise, elite reuse and decaying "
        "population), mppi, or ps (MuJoCo MPC's predictive sampling)",
    )
    group.add_argument(
        "--knots",
        type=_at_least(1),
        default=None,
        help="search K knots per sequence instead of per-step actions (the default)",
    )
    group.add_argument(
        "--interpolation",
        choices=INTERPOLATIONS,
        default=None,
        help="actions between knots: zero (hold), linear or cubic (default: zero)",
    )
    for name, (field, owners) in option_fields().items():
        kind = int if field.type in (int, "int") else float
        group.add_argument(
            f"--{name.replace('_', '-')}",
            type=_number(kind),
            default=None,
            help=f"{field.metadata['help']} (default: {field.default}; {', '.join(owners)})",
        )


def _planner_fields(args: argparse.Namespace) -> dict:
    """The planner's fields given on the command line (the others keep their defaults)."""
    names = [f.name for f in dataclasses.fields(PlannerConfig)]
    fields = {name: getattr(args, name) for name in names if hasattr(args, name)}
    return {k: v for k, v in fields.items() if v is not None or k == "population_size"}


RENDER_MODE_IS_OURS = (
    "render_mode is not an env keyword prhea passes on: it renders offscreen itself "
    "(play --video, prhea report)"
)


def _key_value(text: str) -> tuple[str, Any]:
    """KEY:VALUE, as RL Baselines3 Zoo spells env keyword arguments; VALUE is a Python
    literal (a number, True, (0.8, 2.0), 'text') or else the text itself (a path)."""
    key, sep, value = text.partition(":")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(
            f"expected KEY:VALUE, got {text!r} (--env-kwargs takes every word after it: give "
            "the env id first)"
        )
    if key == "render_mode":
        raise argparse.ArgumentTypeError(RENDER_MODE_IS_OURS)
    try:
        parsed = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        if value[:1] in "([{'\"":  # meant as a literal, not as text such as a path
            raise argparse.ArgumentTypeError(
                f"{text!r}: {value!r} is not a whole Python literal (a number, True, "
                "(0.8, 2.0), 'text')"
            ) from None
        parsed = value
    try:
        json.dumps(parsed)  # they are recorded in trajectories, checkpoints and configs
    except TypeError:
        raise argparse.ArgumentTypeError(f"{text!r}: the value must be plain data") from None
    return key, list(parsed) if isinstance(parsed, tuple) else parsed


class _KeyValues(argparse.Action):
    """KEY:VALUE pairs into one dict, over every use of the option; a key given twice is
    an error (which value was meant is not for prhea to guess)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        merged = dict(getattr(namespace, self.dest, None) or {})
        for key, value in values:
            if key in merged:
                parser.error(f"argument {option_string}: {key} is given twice")
            merged[key] = value
        setattr(namespace, self.dest, merged)


def _add_env_kwargs(parser, recorded: bool = True) -> None:
    parser.add_argument(
        "--env-kwargs",
        type=_key_value,
        nargs="+",
        action=_KeyValues,
        default={},
        metavar="KEY:VALUE",
        help="keyword arguments for gymnasium.make, e.g. xml_file:/path/hopper.xml "
        "frame_skip:5 healthy_z_range:(0.8,2.0)"
        + (
            "; recorded with the trajectories, checkpoints and run configs, and used again "
            "by replay and --resume"
            if recorded
            else " (default with --checkpoint: those the networks were trained in)"
        ),
    )


def _add_threads(parser) -> None:
    parser.add_argument(
        "--threads",
        type=_at_least(1, MAX_THREADS),
        default=None,
        help="simulation threads (default: all cores available to this process)",
    )


def _planner_config(args: argparse.Namespace) -> PlannerConfig:
    try:
        config = PlannerConfig(**_planner_fields(args))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if config.knots is None and "interpolation" in getattr(args, "explicit", ()):
        raise UsageError("--interpolation needs --knots")  # zero too: per-step actions
    return config


def _grid_keys_text() -> str:
    """The keys a grid file takes, from `prhea.grid`'s documentation (one text for both)."""
    from prhea import grid

    doc = grid.__doc__ or ""
    return doc[doc.index("A grid file") :].replace("`", "").strip()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("prhea")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="prhea",
        description="Rolling-horizon evolution (RHEA, p-RHEA) on an exact, native copy of "
        "a Gymnasium MuJoCo env.",
    )
    parser.add_argument("--version", action="version", version=f"prhea {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    play = sub.add_parser(
        "play",
        help="plan and play episodes in the real Gymnasium env",
        description="Play episodes in the real Gymnasium env: every step, copy the env's "
        "state into the planner's simulator, plan one cycle, and execute the first action.",
    )
    play.add_argument("env_id", help="Gymnasium id, e.g. Hopper-v5")
    play.add_argument(
        "--algo",
        choices=["rhea", "prhea"],
        default="rhea",
        help="rhea: the optimiser alone (CMA-ES unless --optimizer), H=20 and NG=20 unless "
        "set; prhea: with the learned policy and value of --checkpoint, H=20 and NG=5 unless "
        "set",
    )
    play.add_argument(
        "--checkpoint",
        metavar="PATH",
        default=None,
        help="for --algo prhea: a training run directory, a checkpoint .npz file, or "
        f"'pretrained' for the weights shipped with prhea ({', '.join(pretrained_tasks())})",
    )
    play.add_argument("--episodes", type=_at_least(1), default=1, help="number of episodes to play")
    play.add_argument(
        "--seed", type=_at_least(0, SEED_MAX), default=0, help="episode i resets with seed + i"
    )
    play.add_argument(
        "--max-steps",
        type=_at_least(1),
        default=None,
        help="stop each episode after this many steps (default: the env's time limit, 1000 "
        "steps for the paper's tasks; 1000 where the env has none)",
    )
    play.add_argument(
        "--save-trajectories",
        type=Path,
        metavar="DIR",
        default=None,
        help="write one .npz per episode into DIR (env_id, seed, actions, rewards, the "
        "planner's settings as JSON, and env_kwargs where given), which replays exactly in a "
        "fresh Gymnasium env (prhea.replay_return)",
    )
    play.add_argument(
        "--video",
        type=Path,
        metavar="FILE",
        default=None,
        help="record the first episode as an MP4 file, FILE ending in .mp4 (offscreen MuJoCo "
        "rendering, through the model's tracking camera where it has one, else tracking a "
        "robot that moves about by its root body; MUJOCO_GL defaults to egl)",
    )
    play.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout and nothing else"
    )
    play.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_planner_options(play, generations=None, algo=True)

    train = sub.add_parser(
        "train",
        help="train p-RHEA's policy and value networks (Algorithm 1)",
        description="Train p-RHEA (Algorithm 1): plan with the learned prior, execute "
        "T = max(1, floor(L*/2)) steps in the real env, store the samples, learn. The budget "
        "counts simulator steps spent planning. Ctrl-C or SIGTERM checkpoints and exits 130 "
        "(a finished run exits 0).",
    )
    train.add_argument("env_id", nargs="?", default=None, help="Gymnasium id, e.g. Hopper-v5")
    train.add_argument(
        "--seed", type=_at_least(0, SEED_MAX), default=0, help="run seed (networks, search)"
    )
    train.add_argument(
        "--budget",
        type=_at_least(1),
        default=None,
        help="simulator steps spent planning (default 10M; 50M for Ant, HalfCheetah, Humanoid "
        "and Swimmer, as in the paper)",
    )
    train.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="run directory (default runs/<env>-prhea-<seed>-<time>)",
    )
    train.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR exactly where its checkpoint stopped, with its saved "
        "settings; only --budget (no less than the steps done), --threads, --learner, "
        "--checkpoint-every and --checkpoint-minutes may change, and any other option that "
        "differs from the run's is an error",
    )
    train.add_argument(
        "--checkpoint-every",
        type=_at_least(1),
        default=500,
        metavar="CYCLES",
        help="write a checkpoint every this many planning cycles",
    )
    train.add_argument(
        "--checkpoint-minutes",
        type=_positive_float,
        default=5.0,
        help="and at least every this many minutes",
    )
    train.add_argument(
        "--learner",
        choices=LEARNERS,
        default="auto",
        help="network updates: native (prhea's C step, 2 threads; auto picks it where it is "
        "built) or jax (one jitted lax.scan, the reference)",
    )
    train.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_planner_options(train, generations=5, algo=False)
    group = train.add_argument_group("learning (Table IV defaults)")
    group.add_argument(
        "--buffer-size", type=_at_least(1), default=20_000, help="replay buffer size V"
    )
    group.add_argument(
        "--replay-start",
        type=_at_least(0),
        default=None,
        help="replay start size V_start: learning and the value term begin here, at most "
        "--buffer-size (default: 5000, or the buffer size if that is smaller)",
    )
    group.add_argument("--batch-size", type=_at_least(1), default=32, help="minibatch size")
    group.add_argument(
        "--updates-per-cycle", type=_at_least(1), default=50, help="training times per cycle NT"
    )
    group.add_argument(
        "--learning-rate", type=_positive_float, default=3e-3, help="RMSProp learning rate"
    )
    group.add_argument("--rms-decay", type=_probability, default=0.99, help="RMSProp decay factor")
    group.add_argument("--rms-eps", type=_positive_float, default=1e-5, help="RMSProp epsilon")
    group.add_argument(
        "--max-grad-norm", type=_positive_float, default=0.5, help="gradient clipping (global norm)"
    )
    group.add_argument(
        "--max-episode-steps",
        type=_at_least(1),
        default=None,
        help="a training episode's length limit (default: the env's own time limit, 1000 "
        "on the paper's tasks)",
    )
    group.add_argument(
        "--value-target-tau",
        type=_probability,
        default=None,
        metavar="TAU",
        help="not in the paper: bootstrap the value targets from a lagged copy of the value "
        "network, moved this fraction toward the learned one after each learning cycle, "
        "while planning scores with the learned one; against the planner's pull toward "
        "states the value overrates, which can make the value diverge (Walker2d, Swimmer: "
        "docs/benchmarks.md). Default: none, the paper's targets",
    )
    group.add_argument(
        "--value-target-steps",
        type=_at_least(1),
        default=None,
        metavar="N",
        help="not in the paper: value targets are the n-step returns of the executed steps, "
        "bootstrapped from V at the state the agent reached N steps later, instead of the "
        "plan's return bootstrapped from the V(s_L) that planning maximised; against the "
        "planner's pull toward states the value overrates (Swimmer, HalfCheetah: "
        "docs/benchmarks.md). Default: none, the paper's targets",
    )

    experiment = sub.add_parser(
        "experiment",
        help="run a grid of tasks x algorithms x seeds (train and play)",
        description=(
            "Run every job of a grid file (see examples/): p-RHEA jobs train, then every job "
            "plays its evaluation episodes. Finished jobs are skipped on a rerun and interrupted "
            "trainings resume; an interrupted job replays only its unfinished evaluation "
            "episodes. Jobs run in a local process pool, by priority and then the largest first; "
            "the cores are split between the concurrent jobs. A job that fails does not stop the "
            "others: the grid ends with an error naming it. The progress bar shows jobs done and "
            "running and an estimated time left. Ctrl-C or SIGTERM stops the grid: running "
            "trainings checkpoint, and a rerun goes on from there. Each job directory remembers "
            "its settings (job.json): a rerun of an edited grid refuses the jobs whose settings "
            "changed, unless --force; a job given more episodes plays the missing ones (fewer: it "
            "keeps its first ones), and a "
            "p-RHEA job given another training budget (no less than it has trained) trains on to "
            "it and plays again; a job may change its episode_seed until it has played an episode. "
            "One prhea experiment at a time may write an experiment directory."
        ),
        epilog=_grid_keys_text(),
    )
    experiment.add_argument("grid", type=Path, help="grid file (TOML), e.g. examples/small.toml")
    experiment.add_argument(
        "--force",
        action="store_true",
        help="delete and rerun the jobs whose settings differ from those they ran with "
        "(without it such a grid is refused, naming the jobs and what changed); a p-RHEA or "
        "PPO job whose changes are all to its evaluation (episode_seed, episodes, max_steps, "
        "horizon, generations) keeps its training and plays its episodes again; and run a "
        "grid in a directory that another grid (another name) ran in",
    )
    experiment.add_argument(
        "--status",
        action="store_true",
        help="run nothing: print where each job of the grid stands (training steps, "
        "evaluation episodes) and the work left at the speed its files record",
    )
    experiment.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="experiment directory (default experiments/<grid name>)",
    )
    experiment.add_argument(
        "--workers",
        type=_at_least(1, MAX_THREADS),
        default=None,
        help="jobs at a time (default: one per core of --threads); each job gets THREADS / "
        "WORKERS simulation threads (with --ray ADDRESS, each task asks the cluster for that "
        "many CPUs: choose WORKERS so that a task fits a node)",
    )
    experiment.add_argument(
        "--threads",
        type=_at_least(1, MAX_THREADS),
        default=None,
        help="simulation threads in all, split between the jobs running at once (default: "
        "all cores available to this process), e.g. to leave cores of a shared machine free",
    )
    experiment.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run the jobs as Ray tasks: on the cluster at ADDRESS (HOST:PORT of a `ray start "
        "--head`, ray://HOST:PORT, or auto), or on a Ray of its own started here when no "
        "address is given (pip install 'prhea[ray]'); on a cluster a running task sends its job's "
        "changed files back every minute and all of them when it ends, and a stop asks the "
        "running tasks to stop and save first",
    )
    experiment.add_argument(
        "--only",
        nargs="+",
        default=(),
        metavar="PATTERN",
        help="run (or, with --status, show) only the jobs whose TASK/ALGO/seedN matches one of "
        "these shell-style patterns, e.g. 'Hopper-v5/*' or '*/ppo/seed1' (quote them); the "
        "others are left as they are",
    )
    experiment.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    report = sub.add_parser(
        "report",
        help="write tables, figures and videos for an experiment directory",
        description="Write into the experiment directory (or --out DIR): tables.md (Tables "
        "I and II in the paper's layout, unless every algorithm sets its own planner, ours "
        "beside the paper's number where the settings match, then every algorithm of the grid: "
        "mean +- std over all evaluation "
        "episodes of all seeds; per task every algorithm with its simulator steps per executed "
        "action, best first; and the jobs' time), scores.png (the same as bars), budget.png "
        "(return against simulator steps per executed action), "
        "summary.csv (a row per task and algorithm: mean, std, episodes, seeds, steps per "
        "action), curves.png (Figure 2: p-RHEA's training curves, drawn where p-RHEA jobs "
        "trained), reward_trace.png (Figure 3: rewards over one episode) and videos/ (one MP4 "
        "per task and algorithm, replayed from the saved actions and rendered offscreen; "
        "MUJOCO_GL defaults to egl; a rerun keeps the videos whose trajectory is unchanged, "
        "as videos/sources.json records). Figures and videos of an earlier report into the "
        "same folder that this one does not make are removed.",
    )
    report.add_argument("experiment", type=Path, help="an experiment directory")
    report.add_argument(
        "--trace-task",
        default=None,
        help="task of reward_trace.png (Figure 3) (default: Swimmer-v5, as in the paper, or "
        "the first task if the grid lacks it)",
    )
    report.add_argument(
        "--no-videos", action="store_true", help="skip the MP4s (they render offscreen)"
    )
    report.add_argument(
        "--no-progress", action="store_true", help="hide the progress bar of the videos"
    )
    report.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        default=None,
        help="write the report into DIR instead (e.g. docs/results); the runs stay where they are",
    )

    bench = sub.add_parser(
        "bench",
        help="measure planner, raw MuJoCo and Gymnasium-loop throughput",
        description="Measure, in one run on states of a real episode, the simulator steps/s "
        "of the planner, of raw MuJoCo (mujoco.rollout, same threads) and of the original's "
        "Gymnasium set_state + step loop, and print their ratios. With --training RUN_DIR, "
        "measure a training run's own loop against raw MuJoCo on the states it trains on.",
    )
    bench.add_argument("env_id", help="Gymnasium id, e.g. Hopper-v5")
    bench.add_argument(
        "--states", type=_at_least(1), default=10, help="number of episode states to time on"
    )
    bench.add_argument(
        "--seed", type=_at_least(0, SEED_MAX), default=0, help="episode and planner seed"
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    bench.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    bench.add_argument(
        "--horizon", type=_at_least(1), default=20, help="planning horizon H in env steps"
    )
    bench.add_argument(
        "--generations",
        type=_at_least(1),
        default=None,
        help="generations per timed cycle (default 20 for rhea, 5 with --checkpoint)",
    )
    bench.add_argument(
        "--checkpoint",
        metavar="PATH",
        default=None,
        help="time p-RHEA with this run's learned prior, on the states of a p-RHEA episode",
    )
    bench.add_argument(
        "--training",
        metavar="RUN_DIR",
        type=Path,
        default=None,
        help="time a training run instead: --cycles cycles of its own loop (planning, "
        "executed steps, learning) on a copy of it, each followed by raw MuJoCo on the state "
        "the next cycle starts from; the run's settings decide the planner",
    )
    bench.add_argument(
        "--cycles",
        type=_at_least(2),
        default=100,
        help="with --training: training cycles to time, at least 2 (default 100; one more "
        "warms up)",
    )
    bench.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="forward model: auto (fastest exact), native, threads or env-copy",
    )
    _add_optimizer_options(bench)
    _add_threads(bench)
    _add_env_kwargs(bench, recorded=False)
    return parser


def _progress(total: int | None, desc: str, disable: bool, **options):
    from tqdm import tqdm

    options.setdefault("unit", "step")
    return tqdm(total=total, desc=desc, file=sys.stderr, disable=disable, leave=False, **options)


def _say_oversubscribed(threads: int | None) -> None:
    """A line when --threads asks for more threads than the cores this process may run on
    (taskset, a batch system's allocation): they share the cores, which is slower, and the
    results are the same."""
    if threads is None:  # before the import: commands without --threads start no faster
        return
    from prhea.sim.mujoco import default_threads

    cores = default_threads()
    if threads > cores:
        _say(
            f"prhea: note: --threads {threads} is more than the {cores} core"
            f"{'s' * (cores != 1)} this process may run on: the threads share "
            f"{'them' if cores != 1 else 'it'} (slower; the results are the same)"
        )


def _say_never_learned(header: dict) -> None:
    """A line when a training checkpoint's networks never made an update (its run ended
    before the replay buffer held replay_start samples): p-RHEA then plans with the
    initial networks, which a user would not guess from a run directory."""
    counters = header.get("counters")
    if isinstance(counters, dict) and counters.get("updates") == 0:
        _say(
            "prhea: warning: these networks never learned (their training ended before the "
            "replay buffer held replay_start samples): p-RHEA plans with the initial networks"
        )


def _say_numerics(saved_on: dict | None) -> None:
    """A line when the networks were saved on a machine whose arithmetic differs from this
    one's: a seed's returns then differ from the ones measured there (the value's matrix
    products round otherwise), which a user comparing with the README's numbers must know."""
    from prhea.checkpoint import numerics, numerics_differ

    here = numerics()
    differs = numerics_differ(saved_on, here)
    if differs is None:
        return
    there = [b.split(" ", 1)[1] for b in saved_on.get("blas", []) if b.startswith("openblas ")]
    hint = (
        f"; OPENBLAS_CORETYPE={there[0]} runs that machine's BLAS kernels here"
        if len(there) == 1 and saved_on.get("blas") != here["blas"]
        else ""
    )
    _say(
        f"prhea: note: the networks were saved where the arithmetic differs ({differs}): a "
        f"seed's returns may differ from those measured there{hint}"
    )


def _say_env_kwargs(args: argparse.Namespace, used: dict[str, Any], trained: dict) -> None:
    """A line when p-RHEA plays in the env its networks were trained in because no
    --env-kwargs were given, or in another env than that one."""
    from prhea.checkpoint import env_kwargs_options

    shown = " ".join(env_kwargs_options(trained)) or "none"
    if not args.env_kwargs and trained:
        _say(f"prhea: playing in the env the networks were trained in (--env-kwargs {shown})")
    elif args.env_kwargs and used != trained:
        _say(
            f"prhea: warning: the networks were trained with --env-kwargs {shown}; this play "
            f"uses {' '.join(env_kwargs_options(used))}"
        )
    if used == trained:  # the model files the run recorded: edited since?
        from prhea.sim.userenv import env_files

        try:
            recorded = json.loads((Path(args.checkpoint) / "config.json").read_text())
            recorded = recorded.get("env_files") or {}
        except (OSError, ValueError, AttributeError):
            recorded = {}
        now = env_files(used)
        for key in sorted(set(recorded) & set(now)):
            if recorded[key] != now[key]:
                _say(
                    f"prhea: warning: {key} {used[key]!r} was edited (or removed) since the "
                    "networks were trained in it"
                )


def _plan_as_trained(args: argparse.Namespace) -> None:
    """p-RHEA plays with the planner its networks were trained with (a run directory records
    it), for the settings not given on the command line, and says so: the optimiser, its
    settings and the control parametrisation (a policy fitted to iCEM over knots is not
    CMA-ES's per step), the population size, and the fitness's discount, reward scale,
    value weight and sigma scale (V was trained on targets of that discount and scale). H
    and NG stay the play's own (20 and 5 by default, the paper's); where the run's differ,
    the notice names them. A checkpoint file records them in its header; the shipped priors
    are all the paper's defaults. A run directory whose config.json cannot be read is an
    error, not a silent fall back to the defaults."""
    from prhea.checkpoint import CheckpointError, read_header

    path = Path(args.checkpoint)
    try:
        if (path / "config.json").is_file():
            trained = json.loads((path / "config.json").read_text())["config"]
        elif path.is_file():  # a training checkpoint's header holds its run's config
            trained = read_header(path).get("config") or {}
        else:
            return
    except (OSError, ValueError, KeyError, TypeError) as exc:
        if (path / "config.json").is_file():
            raise UsageError(
                f"{path / 'config.json'} is unreadable ({type(exc).__name__}: {exc}): it "
                "records how the networks were trained"
            ) from None
        return  # PlannerAgent names what is wrong with the checkpoint
    except CheckpointError:
        return
    if not isinstance(trained, dict):
        if (path / "config.json").is_file():
            raise UsageError(f"{path / 'config.json'} is unreadable: its config is not a table")
        return
    adopted = {}
    if "optimizer" not in args.explicit and trained.get("optimizer", args.optimizer) != (
        args.optimizer
    ):
        adopted["optimizer"] = trained["optimizer"]
    if "optimizer" not in args.explicit:
        for name in option_fields():
            if name not in args.explicit and trained.get(name) is not None:
                adopted[name] = trained[name]
    if not {"knots", "interpolation"} & set(args.explicit):
        for name, default in (("knots", None), ("interpolation", "zero")):
            if trained.get(name, default) != default:
                adopted[name] = trained[name]
    for name in ("population_size", "gamma", "reward_scale", "value_weight", "sigma_scale"):
        if not hasattr(args, name) or name in args.explicit:
            continue
        default = PlannerConfig.__dataclass_fields__[name].default
        value = trained.get(name, default)
        current = getattr(args, name)
        if value != (default if current is None else current):
            adopted[name] = value
    for name, value in adopted.items():
        setattr(args, name, value)
    if adopted:
        shown = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in adopted.items())
        _say(f"prhea: planning as the networks were trained ({shown}); options given here win")
    kept = {
        name: trained[name]
        for name in ("horizon", "generations")
        if name not in args.explicit
        and isinstance(trained.get(name), int)
        and trained[name] != getattr(args, name)
    }
    if kept:
        shown = " ".join(f"--{name} {value}" for name, value in kept.items())
        _say(
            f"prhea: the networks were trained with {shown}; this plans with --horizon "
            f"{args.horizon} --generations {args.generations} (give {shown} to plan as trained)"
        )


def cmd_play(args: argparse.Namespace) -> int:
    from prhea.evaluate import PlannerAgent
    from prhea.play import VideoRecorder, save_trajectory

    if args.generations is None:
        args.generations = 5 if args.algo == "prhea" else 20
    if args.algo == "prhea" and args.checkpoint is None:
        raise UsageError("--algo prhea needs --checkpoint RUN_DIR")
    if args.algo == "rhea" and args.checkpoint is not None:
        raise UsageError("--checkpoint is for --algo prhea")
    if args.algo == "rhea" and args.value_weight is not None:
        raise UsageError("--value-weight is for --algo prhea: rhea plans without a value")
    if args.seed + args.episodes - 1 > SEED_MAX:
        raise UsageError(f"--seed + --episodes - 1 must be at most {SEED_MAX} (int64 seeds)")
    if args.video is not None:
        _check_video_path(args.video)
    if args.save_trajectories is not None:  # before any episode: an OSError names the path
        args.save_trajectories.mkdir(parents=True, exist_ok=True)
    if args.algo == "prhea":
        _plan_as_trained(args)
    config = _planner_config(args)
    agent = PlannerAgent(
        args.env_id,
        config,
        args.checkpoint if args.algo == "prhea" else None,
        args.threads,
        render=args.video is not None,
        env_kwargs=args.env_kwargs or None,  # none given: p-RHEA's trained env
    )
    if args.algo == "prhea":
        _say_env_kwargs(args, agent.env_kwargs, agent.trained_env_kwargs)
        _say_numerics(agent.trained_numerics)
        _say_never_learned(agent.trained_header)
    max_steps = args.max_steps or agent.episode_limit
    if max_steps > agent.episode_limit:  # the env's TimeLimit truncates first
        _say(
            f"prhea: note: --max-steps {max_steps} is more than the env's time limit of "
            f"{agent.episode_limit} steps, which ends each episode first"
        )
        max_steps = agent.episode_limit
    episodes, saved = [], []
    planner = _planner_settings(config, agent.population_size)
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            bar = _progress(
                max_steps,
                f"episode {i + 1}/{args.episodes} seed {seed}",
                args.json or args.no_progress,
            )

            def on_step(step: int, score: float, sim_steps: int, rate: float, bar=bar) -> None:
                bar.set_postfix(ret=f"{score:.1f}", sim_steps_s=f"{rate:.0f}", refresh=False)
                bar.update(1)

            recorder = VideoRecorder(agent.env, args.video) if args.video and i == 0 else None
            try:
                episode = agent.play(seed, max_steps, on_step=on_step, on_frame=recorder)
            finally:
                if recorder is not None:
                    recorder.close(keep=sys.exc_info()[0] is None)
            bar.close()
            episodes.append(episode)
            if args.save_trajectories is not None:
                name = f"{_file_name(args.env_id)}-{args.algo}-seed{seed}.npz"
                path = args.save_trajectories / name
                if path.exists() and not saved:
                    _say(f"prhea: replacing the trajectories of an earlier play in {path.parent}")
                save_trajectory(path, args.env_id, episode, agent.env_kwargs, planner)
                saved.append(path)
            if not args.json:
                print(
                    f"episode {i + 1}: seed {seed}, return {episode.score:.2f}, "
                    f"length {episode.length}, {episode.sim_steps} sim steps in "
                    f"{episode.wall_s:.1f} s",
                    file=sys.stderr,
                )
    except KeyboardInterrupt:
        if args.json and episodes:  # the finished episodes, for a script reading stdout
            print(
                json.dumps(
                    {**_play_result(args, agent, planner, max_steps, episodes), "interrupted": True}
                )
            )
        raise
    finally:
        agent.close()
    result = _play_result(args, agent, planner, max_steps, episodes)
    per_action = result["sim_steps_per_action"]
    if args.json:
        print(json.dumps(result))
    else:
        if saved:
            noun = "trajectory" if len(saved) == 1 else "trajectories"
            _say(f"prhea: {len(saved)} {noun} written to {args.save_trajectories}")
        if args.video:
            _say(f"prhea: video of episode 1 written to {args.video}")
        knots = (
            f" over {config.knots} {config.interpolation} knot{'s' * (config.knots != 1)}"
            if config.knots
            else ""
        )
        weight = f" value weight {config.value_weight:g}" if config.value_weight != 1 else ""
        print(
            f"{args.env_id} {args.algo} H={config.horizon} NG={config.generations} "
            f"NP={agent.population_size} {config.optimizer}{knots}{weight}: return "
            f"{result['mean']:.2f} +- {result['std']:.2f} over {len(episodes)} "
            f"episode{'s' if len(episodes) != 1 else ''}, {per_action:.0f} sim steps per "
            "executed action"
        )
    return 0


def _play_result(
    args: argparse.Namespace, agent: Any, planner: dict, max_steps: int, episodes: list
) -> dict[str, Any]:
    """`prhea play --json`'s object: the planner, the env, each episode and their return."""
    scores = np.array([e.score for e in episodes])
    per_action = sum(e.sim_steps for e in episodes) / max(sum(e.length for e in episodes), 1)
    result = {
        "env": args.env_id,
        "algo": args.algo,
        **planner,
        "threads": agent.model.threads,
        "backend": agent.model.backend,
        "max_steps": max_steps,
        "episodes": [e.summary() for e in episodes],
        "mean": float(scores.mean()),
        "std": float(scores.std()),
        "sim_steps_per_action": per_action,
    }
    if agent.env_kwargs:
        result["env_kwargs"] = agent.env_kwargs
    return result


def _file_name(env_id: str) -> str:
    """An env id as part of a file name: a module-qualified id's ':' and a namespace's '/'
    become '_' (a ':' breaks scp and Windows)."""
    return env_id.replace(":", "_").replace("/", "_")


def _planner_settings(config: PlannerConfig, population_size: int) -> dict[str, Any]:
    """What a played or timed planner was, for its JSON and its trajectories: H, NG, NP,
    the optimiser with every setting it ran with (its defaults included), the controls."""
    from prhea.optim import OPTIMIZERS

    settings = dataclasses.asdict(
        OPTIMIZERS[config.optimizer].Config(**config.optimizer_settings())
    )
    return {
        "horizon": config.horizon,
        "generations": config.generations,
        "population_size": population_size,
        "optimizer": config.optimizer,
        "optimizer_settings": settings,
        "knots": config.knots,
        "interpolation": config.interpolation if config.knots else None,
        "gamma": config.gamma,
        "reward_scale": config.reward_scale,
        # not in the paper: recorded only where it is not the paper's 1
        **({"value_weight": config.value_weight} if config.value_weight != 1 else {}),
    }


def _check_video_path(path: Path) -> None:
    """Refuse, before any episode is played, a video path that cannot be written."""
    if path.suffix.lower() != VIDEO_SUFFIX:
        raise UsageError(f"--video writes MP4 files: give a FILE ending in .mp4, not {path}")
    if path.is_dir():
        raise UsageError(f"--video {path} is a directory; give a FILE ending in .mp4")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):  # the recorder writes its frames there
            pass
    except OSError as exc:  # named by the folder, not by the probe's temporary file
        blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
        if blocking is not None:
            raise UsageError(f"--video {path}: {blocking} is a file, not a folder") from None
        raise UsageError(
            f"--video {path}: cannot write in {path.parent} ({exc.strerror})"
        ) from None


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The `TrainConfig` of a new `prhea train` run from its options."""
    from prhea.sim.userenv import resolve_env_kwargs
    from prhea.train import TrainConfig

    return TrainConfig(
        env_id=args.env_id,
        seed=args.seed,
        budget=args.budget or 0,
        env_kwargs=resolve_env_kwargs(args.env_kwargs),  # a resume elsewhere finds the file
        **_planner_fields(args),
        buffer_size=args.buffer_size,
        replay_start=(
            min(5_000, args.buffer_size) if args.replay_start is None else args.replay_start
        ),
        batch_size=args.batch_size,
        updates_per_cycle=args.updates_per_cycle,
        learning_rate=args.learning_rate,
        rms_decay=args.rms_decay,
        rms_eps=args.rms_eps,
        max_grad_norm=args.max_grad_norm,
        max_episode_steps=args.max_episode_steps,
        value_target_tau=args.value_target_tau,
        value_target_steps=args.value_target_steps,
        checkpoint_every_cycles=args.checkpoint_every,
        checkpoint_every_minutes=args.checkpoint_minutes,
    )


@contextlib.contextmanager
def _held_stops() -> Iterator[list[int]]:
    """Ctrl-C and SIGTERM are noted, not raised, while the block runs (setting up a run:
    a KeyboardInterrupt inside JAX's first compilation crashed the exit with a segfault)."""
    held: list[int] = []
    with handling(lambda signum, frame: held.append(signum)):
        yield held


def cmd_train(args: argparse.Namespace) -> int:
    import time

    from prhea.train import Trainer

    if args.resume is not None:
        _check_resume_options(args)
        given = getattr(args, "explicit", set())
        cadence = {
            field: getattr(args, dest) for dest, field in _OPTION_FIELDS.items() if dest in given
        }
        with _held_stops() as held:
            trainer = Trainer.resume(args.resume, args.threads, args.budget, args.learner, cadence)
    else:
        if args.env_id is None:
            raise UsageError("give ENV_ID, or --resume RUN_DIR")
        # a clear error for an unknown id or keyword, before any output
        make_env(args.env_id, **args.env_kwargs).close()
        _planner_config(args)  # a clear error for bad planner options
        try:
            config = _train_config(args)
        except ValueError as exc:  # settings that only conflict together
            raise UsageError(str(exc)) from None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = f"{_file_name(args.env_id)}-prhea-{args.seed}-{stamp}"
        out = args.out or Path("runs") / name
        with _held_stops() as held:
            trainer = Trainer.create(config, out, args.threads, args.learner)
    if held:  # Ctrl-C or SIGTERM while the run was set up: stop before its first cycle
        trainer.close()
        left = (
            "is as its last checkpoint left it"
            if args.resume is not None
            else "has no checkpoint yet: the same command starts it afresh"
        )
        _say(f"prhea: interrupted while setting up the run; {trainer.run_dir} {left}")
        return 130
    budget = trainer.config.total_budget
    bar = _progress(budget, f"train {trainer.config.env_id}", args.no_progress)
    bar.unit, bar.unit_scale = "sim step", True
    bar.update(trainer.counters.sim_steps)

    def progress(counters, rate: float) -> None:
        bar.set_postfix(
            episodes=counters.episodes,
            last_score=f"{trainer.last_score:.1f}" if trainer.last_score is not None else "-",
            sim_steps_s=f"{rate:.0f}",
            refresh=False,
        )
        bar.update(min(counters.sim_steps, budget) - bar.n)

    counters = trainer.run(progress)
    bar.close()
    done = counters.sim_steps >= budget
    print(
        f"{'finished' if done else 'stopped; resume with --resume'} {trainer.run_dir}: "
        f"{counters.sim_steps} sim steps, {counters.episodes} "
        f"episode{'s' * (counters.episodes != 1)}, "
        f"{counters.wall_s:.0f} s ({counters.sim_steps / max(counters.wall_s, 1e-9):.0f} sim "
        f"steps/s, learning {counters.learn_s / max(counters.wall_s, 1e-9):.1%} of the time)",
        file=sys.stderr,
    )
    start = trainer.config.replay_start
    losses = (counters.policy_loss, counters.value_loss)
    if len(trainer.buffer) >= start and not all(math.isfinite(loss) for loss in losses):
        _say(
            f"prhea: warning: the training diverged (last losses: policy {losses[0]:.3g}, value "
            f"{losses[1]:.3g}); its networks are not usable: lower --learning-rate"
        )
    if done and len(trainer.buffer) < start:  # the networks are still the initial ones
        remedy = (
            f"train on with --resume {trainer.run_dir} --budget N (a run keeps its --replay-start)"
            if args.resume is not None
            else "raise --budget or lower --replay-start"
        )
        _say(
            f"prhea: note: learning never started: it waits for {start} samples (one per "
            f"executed step) and the run executed {len(trainer.buffer)}; {remedy}"
        )
    print(trainer.run_dir)
    return 0 if done else 130  # stopped by a signal, as every other command's Ctrl-C


def _say_ppo_defaults(jobs: list) -> None:
    """A line for each task whose PPO jobs train with Stable-Baselines3's defaults: RL
    Baselines3 Zoo tunes only the paper's tasks (`prhea.ppo.ZOO`)."""
    from prhea.ppo import ZOO

    for task in sorted({job.task for job in jobs if job.algo.kind == "ppo"} - set(ZOO)):
        _say(
            f"prhea: note: RL Baselines3 Zoo has no PPO settings for {task}; its ppo jobs "
            "train with Stable-Baselines3's defaults (n_steps 2048: budgets round up to it)"
        )


def cmd_experiment(args: argparse.Namespace) -> int:
    from prhea.experiment import (
        check_out,
        check_planners,
        duration_text,
        jobs_of,
        load_grid,
        run_experiment,
        saved_name,
        select_jobs,
    )

    if args.status and (args.force or args.ray is not None):
        raise UsageError(f"--status runs nothing: drop {'--force' if args.force else '--ray'}")
    grid = load_grid(args.grid)
    from prhea.sim.mujoco import UnsupportedEnvError

    for task in grid.tasks:  # bad ids fail here, first
        try:
            make_env(task, **grid.env_kwargs.get(task, {})).close()
        except UnsupportedEnvError as exc:
            raise UsageError(f"grid {args.grid}: tasks: {exc}") from None
    out = args.out or Path("experiments") / grid.name
    check_out(out)
    held = saved_name(out)
    if held not in (None, grid.name):  # the jobs still say whether they match
        if not (args.force or args.status):
            # its report would show only this grid's jobs, hiding the other grid's results
            raise UsageError(
                f"{out} holds the experiment {held!r}, and this grid is {grid.name!r}: give "
                f"it its own --out, name it {held!r} if it is the same experiment, or --force "
                "to run it there (the report then shows only its jobs)"
            )
        _say(f"prhea: note: {out} holds the experiment {held!r}; this grid is {grid.name!r}")
    jobs = select_jobs(jobs_of(grid), tuple(args.only))
    check_planners(jobs, grid.env_kwargs)
    _say_ppo_defaults(jobs)
    if args.status:
        from prhea.experiment import grid_status

        print("\n".join(grid_status(grid, out, args.workers, tuple(args.only), args.threads)))
        return 0
    if args.ray not in (None, "local"):
        from prhea.experiment import _check_reachable

        _check_reachable(args.ray)  # before the progress bar: an error is its only line
    bar = _progress(
        len(select_jobs(jobs_of(grid), tuple(args.only))),
        f"experiment {grid.name}",
        args.no_progress,
        bar_format="{desc}: {n_fmt}/{total_fmt} jobs done [{elapsed}{postfix}]",
    )

    def progress(done: int, running: int, total: int, eta: float) -> None:
        bar.set_postfix({"running": running, "left": duration_text(eta)}, refresh=False)
        bar.n = done
        bar.refresh()

    results = run_experiment(
        grid, out, args.workers, progress, args.ray, args.force, tuple(args.only), args.threads
    )
    bar.close()
    jobs = f"{len(results)} job{'s' * (len(results) != 1)}"
    print(f"{jobs} finished in {out}; next: prhea report {out}", file=sys.stderr)
    print(out)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from prhea.report import write_report

    bar = None

    def progress(done: int, total: int, name: str) -> None:
        nonlocal bar
        if bar is None:
            bar = _progress(total, "report: videos", args.no_progress, unit="video")
        bar.set_postfix_str(name, refresh=False)
        bar.update(done - bar.n)

    try:
        written = write_report(
            args.experiment, args.trace_task, not args.no_videos, args.out, progress
        )
    except OSError as exc:  # an experiment directory one may read but not write
        if args.out is not None or exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise
        where = Path(exc.filename).parent if exc.filename else args.experiment
        raise UsageError(
            f"cannot write the report in {where} ({exc.strerror}): give it --out DIR"
        ) from None
    finally:
        if bar is not None:
            bar.close()
    for path in written:
        print(path)
    return 0


def _check_fits(env_id: str, config: PlannerConfig, env_kwargs: dict | None = None) -> None:
    """Refuse, before any output, planner settings whose cycle would not fit in memory."""
    from prhea.planner import Planner
    from prhea.sim import make_forward_model

    env = make_env(env_id, **(env_kwargs or {}))
    try:
        model = make_forward_model(env, 1)
        try:
            Planner(model, config, np.random.default_rng(0))
        finally:
            model.close()
    finally:
        env.close()


# What `bench --training` may be given besides the run; the run decides the planner
TRAINING_BENCH_OPTIONS = ("env_id", "training", "cycles", "seed", "json", "threads", "no_progress")


def cmd_bench(args: argparse.Namespace) -> int:
    from prhea.bench import run_bench

    if args.training is not None:
        return _bench_training(args)
    if "cycles" in args.explicit:
        raise UsageError("--cycles: only with --training RUN_DIR")
    if args.generations is None:
        args.generations = 5 if args.checkpoint else 20
    if args.checkpoint is not None:  # time the planner as `play --checkpoint` plays it
        from prhea.checkpoint import env_kwargs_options, load_for, trained_env_kwargs

        _plan_as_trained(args)
        header = load_for(args.checkpoint, args.env_id)[0]
        _say_never_learned(header)
        if not args.env_kwargs:
            args.env_kwargs = trained_env_kwargs(header)
            if args.env_kwargs:
                shown = " ".join(env_kwargs_options(args.env_kwargs))
                _say(f"prhea: timing in the env the networks trained in (--env-kwargs {shown})")
    skip = ("horizon", "generations", "population_size")
    options = {k: v for k, v in _planner_fields(args).items() if k not in skip}
    # makes the env: an unknown id or keyword fails here too, before the bar is drawn
    _check_fits(args.env_id, _planner_config(args), args.env_kwargs)
    bar = _progress(args.states, f"bench {args.env_id}", args.json or args.no_progress)
    result = run_bench(
        args.env_id,
        threads=args.threads,
        horizon=args.horizon,
        generations=args.generations,
        states=args.states,
        seed=args.seed,
        backend=args.backend,
        progress=lambda: bar.update(1),
        checkpoint=args.checkpoint,
        planner_options=options,
        env_kwargs=args.env_kwargs,
    )
    bar.close()
    summary = result.as_dict()
    return _print_bench(
        summary,
        args.json,
        f"{result.env_id} {result.algo} ({result.optimizer}"
        f"{f' over {result.knots} {result.interpolation} knots' if result.knots else ''}): "
        f"H={result.horizon} "
        f"NP={result.population_size} "
        f"threads={result.threads}, {result.states} state{'s' * (result.states != 1)} x "
        f"{result.generations} generation{'s' * (result.generations != 1)}\n"
        f"  planner        {result.planner:10.0f} sim steps/s\n"
        f"  raw MuJoCo     {result.raw:10.0f} sim steps/s\n"
        f"  Gymnasium loop {result.gym_loop:10.0f} sim steps/s\n"
        f"  planner / raw MuJoCo      {summary['planner_vs_raw']:.3f}\n"
        f"  planner / Gymnasium loop  {summary['planner_vs_gym_loop']:.3f}\n"
        f"  raw / Gymnasium loop      {summary['raw_vs_gym_loop']:.3f}\n"
        f"  planner time in simulation {summary['planner_time_in_simulation']:.1%}",
    )


def _print_bench(summary: dict, as_json: bool, text: str) -> int:
    """A bench's result: one JSON object with --json, else the lines for a person."""
    print(json.dumps(summary) if as_json else text)
    return 0


def _bench_training(args: argparse.Namespace) -> int:
    from prhea.bench import check_training_run, run_training_bench

    other = sorted(set(args.explicit) - set(TRAINING_BENCH_OPTIONS) - {"command"})
    if other:
        flags = ", ".join("--" + name.replace("_", "-") for name in other)
        raise UsageError(f"{flags}: with --training the run's own settings are timed")
    check_training_run(args.training, args.env_id)
    # one more cycle than timed: the first warms up
    bar = _progress(
        args.cycles + 1,
        f"bench {args.env_id} training",
        args.json or args.no_progress,
        unit="cycle",
    )
    result = run_training_bench(
        args.env_id, args.training, args.cycles, args.threads, args.seed, lambda: bar.update(1)
    )
    bar.close()
    summary = result.as_dict()
    return _print_bench(
        summary,
        args.json,
        f"{result.env_id} training ({args.training}), threads={result.threads}, "
        f"{result.cycles} cycles\n"
        f"  training       {result.training:10.0f} sim steps/s "
        f"({result.learn_share:.1%} of it learning)\n"
        f"  raw MuJoCo     {result.raw:10.0f} sim steps/s (the same states)\n"
        f"  training / raw MuJoCo     {summary['training_vs_raw']:.3f}",
    )


# What `train --resume` may change; every other option must agree with the saved run.
RESUME_OPTIONS = (
    "budget",
    "threads",
    "learner",
    "no_progress",
    "checkpoint_every",
    "checkpoint_minutes",
)
_OPTION_FIELDS = {  # option dest -> TrainConfig field, where the names differ
    "checkpoint_every": "checkpoint_every_cycles",
    "checkpoint_minutes": "checkpoint_every_minutes",
}


def _explicit_options(parser: argparse.ArgumentParser, argv: list[str] | None) -> set[str]:
    """The dests of the options given on the command line (not left at their defaults)."""
    actions = [a for p in _subparsers(parser) for a in p._actions] + parser._actions
    saved = [(a, a.default) for a in actions]
    try:
        for action in actions:
            action.default = argparse.SUPPRESS
        return set(vars(parser.parse_args(argv)))
    finally:
        for action, default in saved:
            action.default = default


def _subparsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    groups = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return [p for g in groups for p in g.choices.values()]


def _check_resume_options(args: argparse.Namespace) -> None:
    """`train --resume RUN_DIR` continues the saved run: an option that would change it is an
    error naming the option and the run's value (only `RESUME_OPTIONS` may change)."""
    if args.out is not None:
        raise UsageError("--resume continues its own run directory; drop --out")
    try:
        saved = json.loads((args.resume / "config.json").read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # Trainer.resume says what is wrong with the directory
    if not isinstance(saved, dict):
        return  # the same
    flat = {}
    for key, value in saved.items():  # nested sections (planner, learner) count as fields
        flat.update(value if key in ("planner", "learner") else {key: value})
    conflicts = []
    for dest in sorted(getattr(args, "explicit", set()) - {"resume", "command", *RESUME_OPTIONS}):
        name = _OPTION_FIELDS.get(dest, dest)
        option = "ENV_ID" if dest == "env_id" else "--" + dest.replace("_", "-")
        given = getattr(args, dest)
        if name not in flat:
            conflicts.append(f"{option} (not a setting of a saved run)")
        elif json.dumps(given, sort_keys=True) != json.dumps(flat[name], sort_keys=True):
            has = flat[name]
            if name == "max_episode_steps" and has is None:
                has = "the env's own time limit"
            elif has is None and name in option_fields():
                has = f"{flat.get('optimizer', 'cmaes')}'s default"
            conflicts.append(f"{option} {given} (the run has {has})")
    if conflicts:
        raise UsageError(
            f"--resume {args.resume} continues the saved run; these options would change it: "
            f"{', '.join(conflicts)}. Only --budget, --threads, --learner and the checkpoint "
            "cadence may change on a resume; start a new run for other settings"
        )


# The modules each command loads, imported while a Ctrl-C is held back (`main`): a
# KeyboardInterrupt inside MuJoCo's C++ bindings while they load aborts the process.
COMMAND_MODULES = {
    "play": ("prhea.evaluate", "prhea.play"),
    # (JAX, for a new run's initial weights, loads inside `Trainer`, under `_held_stops`)
    "train": ("prhea.train",),
    "experiment": ("prhea.experiment", "prhea.jobs"),
    "report": ("prhea.report",),
    "bench": ("prhea.bench",),
}


def main(argv: list[str] | None = None) -> int:
    with _watching_interrupts() as interrupts:
        return _main(argv, interrupts)


def _main(argv: list[str] | None, interrupts: list[int]) -> int:
    try:
        with interrupts_after():
            from prhea.checkpoint import CheckpointError
            from prhea.experiment import ExperimentError, JobInterruptedError
            from prhea.kernel import StaleKernelError
            from prhea.play import ForwardModelMismatchError, NoRenderingError, ReplayMismatchError
            from prhea.ppo import BaselinesUnavailableError
            from prhea.report import ReportError
            from prhea.sim.mujoco import UnsupportedEnvError

        _quiet_mujoco_warnings()
        parser = build_parser()
        if not (sys.argv[1:] if argv is None else argv):  # a bare `prhea`: what it can do
            parser.print_help(sys.stderr)
            return 2
        args = parser.parse_args(argv)
        if args.command in ("train", "bench", "play"):
            args.explicit = _explicit_options(parser, argv)
        _say_oversubscribed(getattr(args, "threads", None))
        with interrupts_after():  # the command's own modules: MuJoCo's rollout, JAX
            for module in COMMAND_MODULES[args.command]:
                importlib.import_module(module)
    except KeyboardInterrupt:
        _say("prhea: interrupted while starting; nothing was done")
        return 130
    commands = {
        "play": cmd_play,
        "train": cmd_train,
        "experiment": cmd_experiment,
        "report": cmd_report,
        "bench": cmd_bench,
    }
    try:
        return commands[args.command](args)
    except BrokenPipeError:  # `prhea ... | head`: the reader has all it wanted
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # as a shell reports a command stopped by SIGPIPE
    except (
        UnsupportedEnvError,
        UsageError,
        MemoryBoundError,
        PlannerSettingsError,
        CheckpointError,
        FileExistsError,
        NoRenderingError,
        OSError,  # unwritable or missing paths given on the command line
        ExperimentError,
        ReportError,
        LearnerUnavailableError,
        StaleKernelError,
        BaselinesUnavailableError,
    ) as exc:
        _say(f"prhea: error: {_one_line(exc)}")
        return 2
    except (ForwardModelMismatchError, ReplayMismatchError) as exc:
        _say(f"prhea: error: {_one_line(exc)}")
        return 1
    except (KeyboardInterrupt, JobInterruptedError):
        _say(f"prhea: interrupted; {_what_was_kept(args)}")
        return 130
    except Exception:
        if not interrupts:
            raise
        # a library that turned the KeyboardInterrupt into an error of its own (an import
        # cut short reads as a missing dependency to Gymnasium)
        _say(f"prhea: interrupted; {_what_was_kept(args)}")
        return 130


@contextlib.contextmanager
def _watching_interrupts() -> Iterator[list[int]]:
    """While active, Ctrl-C stops the command whenever it comes, and is noted in the list
    given (one entry per SIGINT). A KeyboardInterrupt raised while Python runs a garbage
    collector callback (JAX registers one) cannot propagate: Python reports it as
    unraisable and goes on, and the command ran to its end. The hook sends such an
    interrupt again, to whatever handles SIGINT then, from a thread of its own: sent from
    inside the hook, it would be raised there and be swallowed in turn."""
    previous = sys.unraisablehook
    interrupts: list[int] = []

    def hook(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            threading.Timer(0.01, _thread.interrupt_main).start()
        else:
            previous(unraisable)

    def on_sigint(signum: int, frame: Any) -> None:
        interrupts.append(signum)
        signal.default_int_handler(signum, frame)

    sys.unraisablehook = hook
    try:
        with handling(on_sigint, (signal.SIGINT,)):
            yield interrupts
    finally:
        sys.unraisablehook = previous


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror and str(exc).startswith("[Errno"):
        # the system's own words, without Python's "[Errno 17]": "afile: File exists"
        paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
        where = " -> ".join(paths)
        hint = (
            " (a directory was expected)"
            if isinstance(exc, FileExistsError | NotADirectoryError)
            else ""
        )
        return f"{where}: {exc.strerror}{hint}" if where else exc.strerror
    return " ".join(str(exc).split())


def _say(line: str) -> None:
    """Print `line` on stderr on a line of its own: progress bars still drawn (an error cut
    their loop short) are closed first, so that the line does not continue a bar's."""
    tqdm = sys.modules.get("tqdm")
    shown = [b for b in getattr(getattr(tqdm, "tqdm", None), "_instances", ()) if not b.disable]
    for bar in shown:
        bar.close()  # on a terminal, this erases the bar's line
    if shown and not sys.stderr.isatty():
        sys.stderr.write("\n")  # elsewhere, its text stays: end its line
    print(line, file=sys.stderr)


def _what_was_kept(args: argparse.Namespace) -> str:
    """What an interrupted command leaves behind, for the line that says it stopped."""
    if args.command == "play":
        kept = (
            f"the finished episodes' trajectories are in {args.save_trajectories}"
            if args.save_trajectories is not None
            else "nothing was saved (--save-trajectories DIR keeps each finished episode)"
        )
        video = f", and {args.video} if its episode finished" if args.video else ""
        return f"{kept}{video}; play has no resume: a rerun plays every episode again"
    if args.command == "bench":
        return "a bench saves nothing: a rerun times every state again"
    if args.command == "report":
        return "a rerun writes the report again, keeping the videos already rendered"
    if args.command == "train":
        if args.resume is not None:
            return f"{args.resume} is as its last checkpoint left it"
        return "no run was started"
    return "what finished is saved, and a rerun resumes"


def _quiet_mujoco_warnings() -> None:
    """MuJoCo prints model-compiler warnings on stdout; send them to stderr instead, each
    distinct message once per process (Gymnasium's HalfCheetah XML warns at every load, and
    a command loads a task's model several times), but for a deprecation in one of
    Gymnasium's own model files, which is not the user's to act on."""
    import mujoco

    from prhea.sim.userenv import asset_deprecation

    seen: set[str] = set()

    def warn(message: str) -> None:
        message = message.strip()
        if message not in seen and not asset_deprecation(message):
            seen.add(message)
            print(f"MuJoCo: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(warn)


if __name__ == "__main__":
    sys.exit(main())
