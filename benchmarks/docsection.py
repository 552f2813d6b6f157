"""Replace one marked section of docs/benchmarks.md, keeping the rest of the file."""

from __future__ import annotations

from pathlib import Path

from prhea.files import atomic_write_bytes

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def write_section(name: str, lines: list[str]) -> None:
    """Put `lines` between `<!-- NAME:BEGIN -->` and `<!-- NAME:END -->` (appended at the end
    of the file if the markers are not there yet)."""
    begin, end = f"<!-- {name}:BEGIN -->", f"<!-- {name}:END -->"
    text = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    if begin not in text:
        text = text.rstrip("\n") + f"\n\n{begin}\n{end}\n"
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    atomic_write_bytes(DOC, (head + "\n".join([begin, *lines, end]) + tail).encode())
