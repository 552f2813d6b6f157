"""What the CLI and the API leave on the screen and on disk: errors on their own line, an
interrupted play that says what it kept, help that states defaults, no MuJoCo log file, one
reward check, and no reference to a file the repository lacks."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from prhea import cli
from prhea.planner import Planner
from prhea.play import ForwardModelMismatchError, check_reward

ROOT = Path(__file__).resolve().parents[1]


def _raise(error):
    def plan(self, state):
        raise error

    return plan


def test_an_error_under_a_progress_bar_starts_its_own_line(monkeypatch, capsys):
    monkeypatch.setattr(Planner, "plan", _raise(ForwardModelMismatchError("step 0: test")))
    assert cli.main(["play", "InvertedPendulum-v5", "--max-steps", "5"]) == 1
    err = capsys.readouterr().err
    assert "episode 1/1" in err  # the bar was drawn
    assert re.search(r"(^|\n)prhea: error: step 0: test\n$", err), repr(err)


def test_ctrl_c_in_play_says_what_was_kept(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(Planner, "plan", _raise(KeyboardInterrupt()))
    args = ["play", "InvertedPendulum-v5", "--max-steps", "5", "--no-progress"]
    assert cli.main(args) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing was saved" in err[0] and "no resume" in err[0], err
    assert cli.main([*args, "--save-trajectories", str(tmp_path)]) == 130
    err = capsys.readouterr().err
    assert f"trajectories are in {tmp_path}" in err and "a rerun resumes" not in err


def test_ctrl_c_in_play_json_prints_the_finished_episodes(monkeypatch, capsys):
    plan, calls = Planner.plan, []

    def plan_then_stop(self, state):  # Ctrl-C in the second episode's first step
        calls.append(1)
        if len(calls) > 3:
            raise KeyboardInterrupt
        return plan(self, state)

    monkeypatch.setattr(Planner, "plan", plan_then_stop)
    args = ["play", "InvertedPendulum-v5", "--max-steps", "3", "--episodes", "4", "--json"]
    assert cli.main([*args, "--generations", "1", "--threads", "1"]) == 130
    played = json.loads(capsys.readouterr().out)
    assert played["interrupted"] and [e["length"] for e in played["episodes"]] == [3]


def test_play_help_states_the_max_steps_default():
    result = subprocess.run(
        [sys.executable, "-m", "prhea.cli", "play", "--help"], capture_output=True, text=True
    )
    text = " ".join(result.stdout.split())
    option = text[text.rindex("--max-steps MAX_STEPS") :]
    assert re.match(r"--max-steps MAX_STEPS [^-]*\(default: [^)]*1000", option), option[:200]


def test_the_cli_prints_a_repeated_mujoco_warning_once():
    # Gymnasium's HalfCheetah XML warns (settotalmass) at every load
    script = (
        "import gymnasium; from prhea import cli; cli._quiet_mujoco_warnings()\n"
        "for _ in range(3): gymnasium.make('HalfCheetah-v5').close()\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("MuJoCo: ")]
    assert len(lines) == 1 and "settotalmass" in lines[0], result.stderr


def test_a_deprecation_in_gymnasiums_own_model_file_is_not_shown(tmp_path):
    # half_cheetah.xml's settotalmass: not the user's to fix; the same XML of one's own is
    import gymnasium

    xml = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "half_cheetah.xml"
    (tmp_path / "cheetah.xml").write_text(xml.read_text())
    play = [sys.executable, "-m", "prhea.cli", "play", "HalfCheetah-v5", "--max-steps", "1"]
    play += ["--generations", "1", "--horizon", "2", "--no-progress"]
    for kwargs, shown in (([], 0), (["--env-kwargs", f"xml_file:{tmp_path}/cheetah.xml"], 1)):
        result = subprocess.run([*play, *kwargs], capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
        assert result.stderr.count("'settotalmass' is deprecated") == shown, result.stderr


def test_play_help_names_every_shipped_prior():
    result = subprocess.run(
        [sys.executable, "-m", "prhea.cli", "play", "--help"], capture_output=True, text=True
    )
    text = " ".join(result.stdout.split())
    shipped = sorted(p.stem for p in (ROOT / "src/prhea/pretrained").glob("*.npz"))
    assert len(shipped) >= 6
    assert all(task in text for task in shipped), (shipped, text)


def test_the_python_api_leaves_no_mujoco_log(tmp_path):
    script = """
import numpy as np
import prhea
from prhea.sim import SimState
env = prhea.make_env("Hopper-v5")
env.reset(seed=0)
model = prhea.make_forward_model(env, threads=1)
good = model.capture(env.unwrapped.data)
physics, nq = good.physics.copy(), model.model.nq
physics[1 + nq : 1 + nq + model.model.nv] = 1e12  # MuJoCo warns about, and resets, this
bad = SimState(physics, good.warmstart, good.record)
assert model.simulate(bad, np.zeros((2, 3, 3))).diverged.all()
"""
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr
    assert "MuJoCo: Nan, Inf or huge value" in result.stderr  # a Python warning
    assert result.stdout == ""
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("reward", "predicted", "ok"),
    [
        (1.0, 1.0, True),
        (1e6, 1e6 * (1 + 1e-10), True),  # relative above 1
        (1e-3, 1e-3 + 1e-10, True),  # absolute below 1
        (1.0, 1.0 + 1e-8, False),
        (1.0, float("nan"), False),  # NaN never matches
        (float("nan"), float("nan"), False),
    ],
)
def test_one_reward_check_serves_play_and_training(reward, predicted, ok):
    if ok:
        check_reward(reward, predicted, "step 3")
    else:
        with pytest.raises(ForwardModelMismatchError, match="step 3: env reward"):
            check_reward(reward, predicted, "step 3")


def test_play_and_train_check_rewards_with_the_one_helper():
    sources = {m: (ROOT / "src" / "prhea" / m).read_text() for m in ("play.py", "train.py")}
    assert all("check_reward(" in source for source in sources.values())
    assert sources["play.py"].count("!= predicted") == 1  # in check_reward
    assert "!= predicted" not in sources["train.py"]


def test_no_file_cites_a_notes_file_the_repository_lacks():
    name = "NOTES" + ".md"
    files = subprocess.run(
        ["git", "ls-files"], capture_output=True, text=True, cwd=ROOT, check=True
    ).stdout.split()
    citing = [
        f
        for f in files
        if (ROOT / f).is_file()
        and not f.startswith("experiments/")
        and name in (ROOT / f).read_text(errors="ignore")
    ]
    assert citing == [] and not (ROOT / name).exists()
    assert (ROOT / "docs" / "implementation-notes.md").is_file()


def test_seeds_fit_in_int64_everywhere():
    assert np.iinfo(np.int64).max == cli.SEED_MAX


# JAX (with optax) takes about 2 s of CPU to import here, more than the rest of a command's
# start-up; only a training (its initial weights, the jax learner) needs it
WITHOUT_JAX = """
import sys
from prhea.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as stop:  # argparse's own refusals
    code = stop.code
assert not {"jax", "optax"} & set(sys.modules), "the command imported JAX"
sys.exit(code)
"""


@pytest.mark.parametrize(
    "args",
    [
        ["play", "Hopper-v5", "--algo", "prhea", "--checkpoint", "pretrained", "--max-steps", "2"],
        ["experiment", "examples/tiny.toml", "--status"],
        ["bench", "InvertedPendulum-v5", "--states", "1", "--generations", "2", "--no-progress"],
        ["report", "experiments/small", "--no-videos", "--no-progress"],
        # a refused training: its options are checked before JAX loads
        ["train", "InvertedPendulum-v5", "--temperature", "0.5"],
    ],
    ids=lambda args: args[0],
)
def test_commands_that_never_learn_run_without_jax(tmp_path, args):
    if args[0] in ("experiment", "report", "train"):  # (a committed grid's report goes aside)
        args = [*args, "--out", str(tmp_path / "out")]
    run = subprocess.run(
        [sys.executable, "-c", WITHOUT_JAX, *args], capture_output=True, text=True, cwd=ROOT
    )
    assert run.returncode == (2 if args[0] == "train" else 0), run.stderr
    assert "imported JAX" not in run.stderr


def test_a_report_that_cannot_be_written_beside_its_results_asks_for_out(
    monkeypatch, capsys, tmp_path
):
    # an experiment directory one may read and not write (a read-only mount, another
    # user's results): the error names it and the way out, not a temporary file
    import errno

    from prhea import report

    def write_report(experiment, *args):
        raise OSError(errno.EROFS, "Read-only file system", str(experiment / ".tables.md.x.tmp"))

    monkeypatch.setattr(report, "write_report", write_report)
    assert cli.main(["report", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"prhea: error: cannot write the report in {tmp_path} (Read-only file system): give "
        "it --out DIR\n"
    )
