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
    child = subprocess.Popen([sys.executable, "-c", HOLDER], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    os.kill(child.pid, signal.SIGCONT)  # while it sleeps
    out, _ = child.communicate(timeout=120)
    running, wall, stopped = map(float, out.split())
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
    child = subprocess.Popen([sys.executable, "-c", LOOPER], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    os.kill(child.pid, signal.SIGSTOP)
    time.sleep(2.5)
    os.kill(child.pid, signal.SIGCONT)
    out, _ = child.communicate(timeout=60)
    back, running, wall = map(float, out.split())
    assert back > -0.05
    assert wall - 2.7 < running < wall - 2.2
