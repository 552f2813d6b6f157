"""Settings too large for any machine are refused in one line before anything is allocated
(the CLI fuzz test found numpy's overflow and 'array is too big' tracebacks here)."""

import subprocess
import sys

import pytest

HUGE = str(2**62)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["play", "Hopper-v5", "--horizon", HUGE], "needs about"),
        (["bench", "Hopper-v5", "--horizon", HUGE], "needs about"),
        (["play", "Hopper-v5", "--horizon", str(10**30)], "at most 9223372036854775807"),
        (["train", "Hopper-v5", "--buffer-size", HUGE], "replay buffer of"),
    ],
)
def test_huge_settings_are_refused_before_any_work(tmp_path, args, needle):
    result = subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args, "--no-progress"] if args[0] != "bench"
        else [sys.executable, "-m", "prhea.cli", *args],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert needle in result.stderr
    assert not list(tmp_path.iterdir())  # no run directory, no files
