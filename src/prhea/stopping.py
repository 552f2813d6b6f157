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


@contextmanager
def interrupts_after() -> Iterator[None]:
    """Hold back Ctrl-C (SIGINT) until the block is over, then raise KeyboardInterrupt if
    one came. For imports: a KeyboardInterrupt raised inside a C extension's initialisation
    turns into an ImportError, or worse. An error of the block after a Ctrl-C is taken as
    its doing (a terminal's Ctrl-C also stops the subprocesses an import may start, as
    pyGLFW's does) and raised as KeyboardInterrupt too."""
    pending: list[int] = []
    with handling(lambda signum, frame: pending.append(signum), (signal.SIGINT,)):
        try:
            yield
        except Exception as exc:
            if pending:
                raise KeyboardInterrupt from exc
            raise
    if pending:
        raise KeyboardInterrupt
