"""Signal handlers swapped in for a block of code and restored after it: how training,
an experiment's workers and the grid's shutdown decide what Ctrl-C and SIGTERM do."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

Handler = Callable[[int, Any], Any] | int | signal.Handlers


@contextmanager
def handling(handler: Handler, signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[None]:
    """While active, `signals` go to `handler` (a function, `SIG_IGN` or `SIG_DFL`); the
    previous handlers come back after. Main thread only, as for `signal.signal`."""
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, old in previous.items():
            # None: a handler not installed from Python; the default is the closest
            signal.signal(s, old if old is not None else signal.SIG_DFL)
