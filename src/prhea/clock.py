"""Wall time that leaves out the time the process was stopped.

A job's recorded wall time (an episode's, a training's, a grid job's) is the time it ran. A
process stopped with SIGSTOP or Ctrl-Z (a pause for a measurement, or a user's) does not run,
but `time.perf_counter` goes on counting: a job paused for an hour read an hour longer, and
the time-left estimates, which are made from these times, read it too. Suspend is not the
problem: the monotonic clock stops while the machine sleeps.

`running()` is `time.perf_counter()` less the stops seen so far. A stop is seen by a daemon
thread that ticks every `TICK` seconds and finds a gap on waking, and confirmed by the
SIGCONT the kernel delivers when the process goes on, so that a tick held up for another
reason (a long call holding the GIL) is never taken for a stop. Where no SIGCONT handler can
be installed (a thread other than the main one starts the clock), stops count as running
time, as before.
"""

from __future__ import annotations

import signal
import threading
import time

TICK = 0.2  # seconds between the watcher's ticks
CLAIM = 5.0  # a gap and a SIGCONT more than this far apart are not the same stop
_lock = threading.RLock()  # reentrant: the SIGCONT handler may run inside `running`
_state = {"stopped": 0.0, "gap": (0.0, -CLAIM), "continued": -CLAIM}
_started = False


def running() -> float:
    """Seconds on `time.perf_counter`'s scale, less the time the process was stopped."""
    if not _started:
        _start()
    with _lock:
        return time.perf_counter() - _state["stopped"]


def stopped_seconds() -> float:
    """The time the process was seen stopped, in all."""
    with _lock:
        return _state["stopped"]


def _start() -> None:
    global _started
    with _lock:
        if _started:
            return
        _started = True
    if threading.current_thread() is not threading.main_thread():
        return
    try:
        previous = signal.signal(signal.SIGCONT, _on_continue)
    except (ValueError, OSError, AttributeError):  # not the main interpreter; no SIGCONT
        return
    if previous not in (signal.SIG_DFL, signal.SIG_IGN, None):  # someone else's: keep theirs
        signal.signal(signal.SIGCONT, previous)
        return
    threading.Thread(target=_watch, name="prhea-clock", daemon=True).start()


def _watch() -> None:
    last = time.perf_counter()
    while True:
        time.sleep(TICK)
        now = time.perf_counter()
        gap = now - last - TICK
        last = now
        if gap > 10 * TICK:
            with _lock:
                if now - _state["continued"] < CLAIM:  # its SIGCONT came first
                    _state["stopped"] += gap
                    _state["continued"] = -CLAIM
                else:
                    _state["gap"] = (gap, now)


def _on_continue(signum: int, frame: object) -> None:
    now = time.perf_counter()
    with _lock:
        gap, seen = _state["gap"]
        if now - seen < CLAIM:  # the watcher saw the gap first
            _state["stopped"] += gap
            _state["gap"] = (0.0, -CLAIM)
        else:
            _state["continued"] = now
