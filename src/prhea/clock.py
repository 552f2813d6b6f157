"""Wall time that leaves out the time the process was stopped.

A job's recorded wall time (an episode's, a training's, a grid job's) is the time it ran. A
process stopped with SIGSTOP or Ctrl-Z (a pause for a measurement, or a user's) does not run,
but `time.perf_counter` goes on counting: a job paused for an hour read an hour longer, and
the time-left estimates, which are made from these times, read it too. Suspend is not the
problem: the monotonic clock stops while the machine sleeps.

`running()` is `time.perf_counter()` less the stops seen so far. The kernel makes SIGCONT
pending when a stopped process goes on, before any of its threads runs again. `start()`
blocks SIGCONT in the calling thread (the CLI calls it first thing, so that every thread
made later, and every process it spawns, inherits the block), so that it stays pending
until `running()`, or a daemon thread that ticks every `TICK` seconds, takes it: the stop
is the time since that thread's last tick. A reading therefore never holds a stop that is
not yet subtracted, and a late tick with no SIGCONT (a long call that held the GIL) is not
a stop. A SIGCONT sent to a running process (`bg`, `kill -CONT`) counts only where it comes
during a call that holds the GIL for more than `GAP` seconds. Where SIGCONT cannot be
blocked first (no POSIX signals, a handler of someone else's, the clock started in another
thread than the main one, or a thread made before `start` that takes the signal), a stop
counts as running time, as it did before.
"""

from __future__ import annotations

import signal
import threading
import time

TICK = 0.2  # seconds between the watcher's ticks
GAP = 10 * TICK  # a stop shorter than this is not looked for
_lock = threading.Lock()
_state = {"stopped": 0.0, "tick": 0.0}
_started = False
_watching = False


def start() -> None:
    """Block SIGCONT in this thread and start watching for stops (once; where possible)."""
    global _started, _watching
    with _lock:
        if _started:
            return
        _started = True
        if threading.current_thread() is not threading.main_thread():
            return
        try:
            if signal.getsignal(signal.SIGCONT) not in (signal.SIG_DFL, signal.SIG_IGN):
                return  # someone else's (None: installed from C): it gets the signal
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGCONT})
        except (ValueError, OSError, AttributeError):  # no POSIX signals, or not here
            return
        _state["tick"] = time.perf_counter()
        _watching = True
    threading.Thread(target=_watch, name="prhea-clock", daemon=True).start()


def running() -> float:
    """Seconds on `time.perf_counter`'s scale, less the time the process was stopped."""
    if not _started:
        start()
    if not _watching:
        return time.perf_counter()
    with _lock:
        now = time.perf_counter()  # before the look: a stop after it is after this reading
        if _take_stop():
            now = time.perf_counter()
        return now - _state["stopped"]


def stopped_seconds() -> float:
    """The time the process was seen stopped, in all."""
    with _lock:
        return _state["stopped"]


def _take_stop() -> bool:
    """Under the lock: whether a SIGCONT was pending; if so, it is taken, and the time since
    the watcher's last tick is a stop, where it is longer than `GAP`."""
    if signal.SIGCONT not in signal.sigpending():
        return False
    signal.sigwait({signal.SIGCONT})  # pending: returns at once, and takes it
    now = time.perf_counter()
    gap = now - _state["tick"] - TICK
    if gap > GAP:
        _state["stopped"] += gap
    _state["tick"] = now
    return True


def _watch() -> None:
    while True:
        time.sleep(TICK)
        with _lock:  # a SIGCONT after an on-time tick ended no stop: it is taken unused
            if not _take_stop():
                _state["tick"] = time.perf_counter()
