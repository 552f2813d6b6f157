"""Recorded wall times leave out the time the process was stopped (SIGSTOP, Ctrl-Z)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from prhea import clock

SLEEPER = """
import sys, time
from prhea import clock
a, b = clock.running(), time.perf_counter()
print("ready", flush=True)
time.sleep(float(sys.argv[1]))
print(clock.running() - a, time.perf_counter() - b, flush=True)
"""


def _sleep_in_child(seconds, stop_for=None):
    child = subprocess.Popen(
        [sys.executable, "-c", SLEEPER, str(seconds)], stdout=subprocess.PIPE, text=True
    )
    assert child.stdout.readline().strip() == "ready"
    if stop_for is not None:
        time.sleep(0.5)
        os.kill(child.pid, signal.SIGSTOP)
        time.sleep(stop_for)
        os.kill(child.pid, signal.SIGCONT)
    out, _ = child.communicate(timeout=60)
    assert child.returncode == 0
    running, wall = map(float, out.split())
    return running, wall


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")
def test_a_stopped_process_does_not_count_its_stop():
    # stopped 0.5 s into a 4-s sleep, for 3 s: the sleep ends 0.5 s after it goes on
    running, wall = _sleep_in_child(4.0, stop_for=3.0)
    assert wall > 3.9  # the child's perf_counter went on while it was stopped
    assert running < wall - 2.5  # the clock did not


def test_a_running_process_counts_all_of_its_time():
    running, wall = _sleep_in_child(1.0)
    assert abs(running - wall) < 0.05


def test_a_late_tick_without_sigcont_is_not_a_stop(monkeypatch):
    """A tick held up by a long call that holds the GIL leaves a gap, but no SIGCONT comes:
    the gap is not counted, and a SIGCONT long after it does not claim it."""
    state = {"stopped": 0.0, "gap": (0.0, -clock.CLAIM), "continued": -clock.CLAIM}
    monkeypatch.setattr(clock, "_state", state)
    now = time.perf_counter()
    state["gap"] = (3.0, now - 2 * clock.CLAIM)  # seen long ago, never confirmed
    clock._on_continue(signal.SIGCONT, None)
    assert clock.stopped_seconds() == 0.0
    state["gap"] = (3.0, time.perf_counter())  # seen just now: this SIGCONT is its end
    clock._on_continue(signal.SIGCONT, None)
    assert clock.stopped_seconds() == 3.0
