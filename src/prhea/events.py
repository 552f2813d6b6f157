"""TensorBoard event files of scalars, written directly (training's `tb/` folder).

An event file is a sequence of TFRecords, each a serialised `Event` protocol buffer
(tensorboard/compat/proto/event.proto); a record is its length (uint64), the masked CRC-32C
of those 8 bytes, the data and the masked CRC-32C of the data, all little-endian. prhea
writes three kinds of event: the file version, a session start (after a resume: TensorBoard
then drops the events past that step, which a run writes again) and scalar summaries. It
encodes them here rather than through tensorboardX, whose import takes 2 to 4 s when torch
is installed (it imports torch), a few percent of a short training run's wall time.
"""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path


def _crc32c_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data`."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> bytes:
    crc = crc32c(data)
    return struct.pack("<I", (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF)


def _varint(value: int) -> bytes:
    out = bytearray()
    value &= (1 << 64) - 1  # int64 as protobuf encodes it
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _event(step: int | None, body: bytes) -> bytes:
    """An `Event`: wall_time (1, double), step (2, int64), then one field of its oneof."""
    head = b"\x09" + struct.pack("<d", time.time())
    if step:  # proto3 leaves a zero out
        head += b"\x10" + _varint(step)
    return head + body


def _float32(value: float) -> bytes:
    try:
        return struct.pack("<f", value)
    except OverflowError:  # beyond float32: protobuf stores an infinity
        return struct.pack("<f", float("inf") if value > 0 else float("-inf"))


class ScalarWriter:
    """Scalars into `folder/events.out.tfevents.<time>.<host>`, as tensorboardX's
    `SummaryWriter(folder, purge_step=...)` writes them (`add_scalar`, `flush`, `close`)."""

    def __init__(self, folder: Path, purge_step: int | None = None) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{str(time.time())[:10]}.{socket.gethostname()}"
        self._file = open(folder / name, "ab")  # noqa: SIM115 (open until close())
        version = _field(3, b"brain.Event:2")  # file_version
        self._write(_event(None, version))
        if purge_step is not None:
            self._write(_event(purge_step, version))
            self._write(_event(purge_step, _field(7, b"\x08\x01")))  # SessionLog START

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        """A `Summary` (5) of one `Value`: tag (1, string), simple_value (2, float)."""
        summary_value = _field(1, tag.encode()) + b"\x15" + _float32(float(value))
        self._write(_event(int(step), _field(5, _field(1, summary_value))))

    def _write(self, data: bytes) -> None:
        length = struct.pack("<Q", len(data))
        self._file.write(length + _masked_crc(length) + data + _masked_crc(data))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()
