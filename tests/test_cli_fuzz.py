"""Property: whatever arguments the CLI is given, it exits 0 or 2 (or reaches its work),
never with a traceback. The commands' work is replaced by a sentinel, so that each example
runs the parsing and every check made before work starts, in a fraction of a second."""

import argparse
import contextlib
import io
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from prhea import cli


class ReachedWork(BaseException):  # noqa: N818  (not an error: the checks all passed)
    """Raised where a command would start its real work."""


def _reached(*args, **kwargs):
    raise ReachedWork


BAD = ["0", "-1", "2.9", "1e400", "nan", "inf", "-inf", "", " ", "9" * 30, str(2**63),
       "Nope-v9", "/nonexistent/x", "x.avi", "k", "é", "--", "-h", "frame_skip:0",
       "healthy_z_range:5", "xml_file:/nope.xml", "nope:1"]  # fmt: skip
GOOD = ["1", "3", "0.5", "0.9", "Hopper-v5", "pretrained", "v.mp4", "frame_skip:5", "traj"]
VALUES = st.sampled_from(BAD + GOOD)
ROOT = Path(__file__).parents[1]
POSITIONAL = {"play": "Hopper-v5", "train": "Hopper-v5", "bench": "Hopper-v5",
              "experiment": str(ROOT / "examples" / "tiny.toml"),
              "report": str(ROOT / "experiments" / "small")}  # fmt: skip


def _options(command: str) -> list[argparse.Action]:
    """The command's options, read off the parser itself, so that every option is tried."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [a for a in sub.choices[command]._actions if a.option_strings and a.dest != "help"]


def _accepted(action: argparse.Action) -> list[str]:
    """The values of GOOD that the option's type takes (all of them where it has none)."""
    accepted = []
    for value in GOOD:
        try:
            if action.type is not None:
                action.type(value)
        except (argparse.ArgumentTypeError, TypeError, ValueError):
            continue
        accepted.append(value)
    return accepted or GOOD


@st.composite
def argv(draw, command: str) -> list[str]:
    """Mostly well-formed command lines with a few bad values: each option takes one of its
    choices or of the values it accepts, or now and then a bad one."""
    words = [command]
    if draw(st.integers(0, 4)):
        words.append(POSITIONAL[command])
    else:
        words.append(draw(st.sampled_from(BAD)))
    actions = _options(command)
    for action in draw(st.lists(st.sampled_from(actions), max_size=3, unique_by=id)):
        words.append(action.option_strings[-1])
        if action.nargs == 0:
            continue
        good = [str(c) for c in action.choices] if action.choices else _accepted(action)
        # mostly values the option accepts, so that the checks after parsing are reached
        words += draw(st.lists(st.sampled_from(good * 20 + BAD), min_size=1, max_size=2))
    return words


@pytest.fixture(autouse=True)
def no_work(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # relative paths among the values land here
    import prhea.bench
    import prhea.evaluate
    import prhea.experiment
    import prhea.report
    import prhea.train

    monkeypatch.setattr(prhea.evaluate.PlannerAgent, "play", _reached)
    monkeypatch.setattr(prhea.train.Trainer, "run", _reached)
    monkeypatch.setattr(prhea.experiment, "run_experiment", _reached)
    monkeypatch.setattr(prhea.experiment, "grid_status", _reached)
    monkeypatch.setattr(prhea.report, "write_report", _reached)
    monkeypatch.setattr(prhea.bench, "run_bench", _reached)
    monkeypatch.setattr(prhea.bench, "run_training_bench", _reached)


@settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@pytest.mark.parametrize("command", sorted(POSITIONAL))
@given(data=st.data())
def test_no_arguments_give_a_traceback(command, data):
    words = data.draw(argv(command))
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            status = cli.main(words)
    except SystemExit as exc:  # argparse: --help, or a usage error
        status = exc.code
    except ReachedWork:
        return
    assert status in (0, 2), (words, status, stderr.getvalue())
    if status == 2:
        assert "Traceback" not in stderr.getvalue()
