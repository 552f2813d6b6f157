"""Recorded wall times leave out the time the process was stopped (SIGSTOP, Ctrl-Z)."""

import os
import signal
import subprocess
import sys
import time

import pytest

SLEEPER = """
import sys, time
from prhea import clock
a, b = clock.running(), time.perf_counter()
print("ready", flush=True)
time.sleep(float(sys.argv[1]))
print(clock.running() - a, time.perf_counter() - b, flush=True)
"""


def _run_child(script, *args, signals=(), timeout=60):
    """The numbers `script` prints last, run in a fresh interpreter that is sent each of
    `signals`, (seconds after the previous one, or after it printed "ready"; signal)."""
    child = subprocess.Popen(
        [sys.executable, "-c", script, *map(str, args)], stdout=subprocess.PIPE, text=True
    )
    assert child.stdout.readline().strip() == "ready"
    for delay, number in signals:
        time.sleep(delay)
        os.kill(child.pid, number)
    out, _ = child.communicate(timeout=timeout)
    assert child.returncode == 0
    return map(float, out.split())


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")
def test_a_stopped_process_does_not_count_its_stop():
    # stopped 0.5 s into a 4-s sleep, for 3 s: the sleep ends 0.5 s after it goes on
    running, wall = _run_child(SLEEPER, 4.0, signals=[(0.5, signal.SIGSTOP), (3.0, signal.SIGCONT)])
    assert wall > 3.9  # the child's perf_counter went on while it was stopped
    assert running < wall - 2.5  # the clock did not


def test_a_running_process_counts_all_of_its_time():
    running, wall = _run_child(SLEEPER, 1.0)
    assert abs(running - wall) < 0.05


HOLDER = """
import sys, time
from prhea import clock
a, b = clock.running(), time.perf_counter()
print("ready", flush=True)
time.sleep(1.0)
sys.setswitchinterval(100.0)  # the loop below keeps the GIL: the watcher's ticks are late
t = time.perf_counter()
while time.perf_counter() - t < 3.0:
    pass
sys.setswitchinterval(0.005)
time.sleep(1.0)
print(clock.running() - a, time.perf_counter() - b, clock.stopped_seconds(), flush=True)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")
def test_late_ticks_and_a_stray_sigcont_are_not_stops():
    """A call that holds the GIL delays the watcher's ticks, and a SIGCONT sent to a running
    process (`bg`, `kill -CONT`) ends no stop: neither is subtracted."""
    # the SIGCONT while it sleeps
    running, wall, stopped = _run_child(HOLDER, signals=[(0.3, signal.SIGCONT)], timeout=120)
    assert stopped == 0.0
    assert abs(running - wall) < 0.05


LOOPER = """
import time
from prhea import clock
a, b = clock.running(), time.perf_counter()
print("ready", flush=True)
last, back = a, 0.0
while time.perf_counter() - b < 4.5:
    now = clock.running()
    back, last = min(back, now - last), now
print(back, clock.running() - a, time.perf_counter() - b, flush=True)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")
def test_the_clock_never_runs_backwards_over_a_stop():
    """A reading just after the process goes on already has the stop left out: an interval
    that starts there is not short by the stop."""
    back, running, wall = _run_child(LOOPER, signals=[(1.0, signal.SIGSTOP), (2.5, signal.SIGCONT)])
    assert back > -0.05
    assert wall - 2.7 < running < wall - 2.2
