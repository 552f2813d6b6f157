"""Files written atomically: a temporary file in the same folder, fsync, then a rename."""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write `payload` to `path` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        default_mode(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def keep_rows(path: Path, header: str, rows: int) -> None:
    """Rewrite a CSV file as `header` and its first `rows` rows: drop rows written after a
    checkpoint and any row torn by a kill (a last line without its newline)."""
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    kept = [line for line in lines[1 : 1 + rows] if line.endswith("\n")]
    atomic_write_bytes(path, (header + "\n" + "".join(kept)).encode())


def default_mode(path: Path) -> None:
    """mkstemp makes files private (0600); give them the mode a plain open() would."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def save_png(fig: Any, path: Path) -> None:
    """Write a matplotlib figure as PNG, atomically, and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


# The file that marks each kind of directory prhea writes
MARKERS = (
    ("grid.json", "an experiment directory"),
    ("job.json", "a grid job's folder"),
    ("config.json", "a training run"),
)


def directory_kind(path: Path) -> str | None:
    """What prhea wrote `path` as ("a training run", "a grid job's folder", "an experiment
    directory"), or None."""
    for marker, kind in MARKERS:
        if (Path(path) / marker).is_file():
            return kind
    return None
