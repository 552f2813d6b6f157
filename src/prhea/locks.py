"""One writer per directory: an advisory lock that names its holder.

A training run, a grid job and an experiment directory each take the lock of their folder
for as long as they write to it. The lock is `fcntl.flock` on `FOLDER/.lock`, which the
kernel releases when the holder dies, however it dies (SIGKILL included), so a crashed run
never leaves a stale lock behind. The file holds the holder's pid, for the error message.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = ".lock"


class LockedError(OSError):
    """Another live process writes to this directory (an `OSError`, like a busy file, so
    that the CLI reports it in one line with exit status 2)."""


class DirectoryLock:
    """The lock of `folder` (created if missing), held until `release()`.

    `what` names the folder in the error a second writer gets ("run directory", "job", ...).
    """

    def __init__(self, folder: Path, what: str) -> None:
        folder = Path(folder)
        self._created = [d for d in (folder, *folder.parents) if not d.exists()]
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            by = f"process {holder}" if holder else "another process"
            raise LockedError(
                f"{what} {folder} is in use by {by}; wait for it to finish or stop it first"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.folder, self._fd = folder, fd

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # closing the last descriptor releases the flock

    def remove(self) -> None:
        """Release the lock and delete its file, and the folders the lock made if nothing
        else is in them. The file goes while the lock is still held, so that no other
        process can hold the old file while a newcomer locks a new one."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                (self.folder / LOCK_FILE).unlink()
        self.release()
        with contextlib.suppress(OSError):
            for folder in self._created:  # innermost first
                folder.rmdir()

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        return int(os.pread(fd, 32, 0).decode().strip() or 0) or None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def locked(folder: Path, what: str) -> Iterator[DirectoryLock]:
    """`with locked(folder, "job"):` holds `folder`'s lock for the block."""
    lock = DirectoryLock(folder, what)
    try:
        yield lock
    finally:
        lock.release()
