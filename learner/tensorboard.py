"""TensorBoard event files written with the standard library and numpy alone (no torch, no
tensorflow), so that the numpy backend's learner and the evaluator can write them too.

``tensorboard --logdir runs`` then shows every run: ``RUN_DIR/tb/`` holds one file per writing
process (``events.out.tfevents.<time>.<host>.<pid>.<name>``). The format is TensorFlow's
TFRecord of ``Event`` protocol buffers, which this module encodes by hand:

    record  = length (uint64 LE) | masked_crc32c(length) (uint32 LE) | data | masked_crc32c(data)
    masked  = ((crc >> 15) | (crc << 17)) + 0xa282ead8   (mod 2^32), crc32c = Castagnoli CRC
    Event   = 1: wall_time (double) | 2: step (int64) | 3: file_version (string) | 5: summary
    Summary = 1: value (repeated)       Value = 1: tag (string) | 2: simple_value (float)

The first record of a file is ``file_version = "brain.Event:2"``. ``read_events`` reads such a
file back, checking both CRCs of every record (the tests use it, and so may anyone without
TensorBoard installed).
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

TB_DIR = "tb"


def _crc32c_table() -> list[int]:
    table = []
    for n in range(256):
        crc = n
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), as TFRecord uses; crc32c(b"123456789") == 0xE3069283."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked(crc: int) -> int:
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # int64 as protobuf writes it
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, wire: int, payload: bytes) -> bytes:
    return _varint(number << 3 | wire) + payload


def _bytes_field(number: int, data: bytes) -> bytes:
    return _field(number, 2, _varint(len(data)) + data)


def _event(wall_time: float, step: int, *, version: str = "",
           scalars: list[tuple[str, float]] | None = None) -> bytes:
    out = _field(1, 1, struct.pack("<d", wall_time)) + _field(2, 0, _varint(step))
    if version:
        out += _bytes_field(3, version.encode())
    if scalars:
        values = b"".join(_bytes_field(1, _bytes_field(1, tag.encode())
                                       + _field(2, 5, struct.pack("<f", value)))
                          for tag, value in scalars)
        out += _bytes_field(5, values)
    return out


class EventWriter:
    """Scalars into ``run_dir/tb/events.out.tfevents.*.<name>``, appended and flushed as they
    come (a killed process loses at most its last record)."""

    def __init__(self, run_dir: Path, name: str) -> None:
        folder = Path(run_dir) / TB_DIR
        folder.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = folder / (f"events.out.tfevents.{int(now)}.{socket.gethostname()}."
                              f"{os.getpid()}.{name}")
        self._file = self.path.open("ab")
        self._write(_event(now, 0, version="brain.Event:2"))

    def scalars(self, step: int, values: dict[str, float], wall_time: float | None = None) -> None:
        """One event holding every ``tag: value`` at ``step`` (frames, by this project's use)."""
        clean = [(tag, float(v)) for tag, v in values.items() if v is not None]
        if clean:
            self._write(_event(time.time() if wall_time is None else wall_time, int(step),
                               scalars=clean))

    def _write(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        self._file.write(header + struct.pack("<I", _masked(crc32c(header))) + data
                         + struct.pack("<I", _masked(crc32c(data))))
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _read_varint(data: bytes, at: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        byte = data[at]
        at += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, at


def _fields(data: bytes):  # type: ignore[no-untyped-def]
    at = 0
    while at < len(data):
        key, at = _read_varint(data, at)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, at = _read_varint(data, at)
        elif wire == 1:
            value, at = data[at:at + 8], at + 8
        elif wire == 5:
            value, at = data[at:at + 4], at + 4
        elif wire == 2:
            size, at = _read_varint(data, at)
            value, at = data[at:at + size], at + size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, value


def read_events(path: Path) -> list[tuple[int, str, float, float]]:
    """(step, tag, value, wall_time) of every scalar in an event file, both CRCs of each record
    checked; ValueError for a damaged record."""
    data, at, out = Path(path).read_bytes(), 0, []
    while at < len(data):
        header = data[at:at + 8]
        if len(header) < 8 or struct.unpack("<I", data[at + 8:at + 12])[0] != _masked(crc32c(header)):
            raise ValueError(f"{path}: damaged record header at byte {at}")
        (size,) = struct.unpack("<Q", header)
        body = data[at + 12:at + 12 + size]
        if len(body) < size or struct.unpack("<I", data[at + 12 + size:at + 16 + size])[0] \
                != _masked(crc32c(body)):
            raise ValueError(f"{path}: damaged record at byte {at}")
        at += 16 + size
        wall, step, summary = 0.0, 0, b""
        for number, value in _fields(body):
            if number == 1:
                (wall,) = struct.unpack("<d", value)
            elif number == 2:
                step = value - (1 << 64) if value >= 1 << 63 else value
            elif number == 5:
                summary = value
        for number, value in _fields(summary):
            if number == 1:
                tag, simple = "", 0.0
                for n, v in _fields(value):
                    if n == 1:
                        tag = v.decode()
                    elif n == 2:
                        (simple,) = struct.unpack("<f", v)
                out.append((step, tag, simple, wall))
    return out
