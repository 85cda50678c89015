"""Reading a PX4 log with pyulog, with one-line errors: not a ULog, truncated, a topic it lacks.

pyulog reads a file cut inside its data section without complaint (it drops the cut message), so
`check_framing` walks the message headers itself: a file whose last message runs past its end was cut, and the
error says at which byte and after which time the data are missing.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
from pyulog import ULog
from pyulog.exceptions import ULogException

from offboard.logs.ulog.writer import MAGIC

HEADER_BYTES = 16


class UlogError(ValueError):
    """A log cannot be used; the message is one line naming the file and what is wrong or missing."""


def check_framing(path: Path) -> None:
    """UlogError if `path` is not a ULog or ends inside a message (a cut file)."""
    data = path.read_bytes()
    if data[:len(MAGIC)] != MAGIC or len(data) < HEADER_BYTES:
        raise UlogError(f"{path}: not a ULog file (no 'ULog' header)")
    start_us = struct.unpack_from("<Q", data, 8)[0]
    offset, last_t = HEADER_BYTES, None
    while offset + 3 <= len(data):
        size, kind = struct.unpack_from("<HB", data, offset)
        end = offset + 3 + size
        if end > len(data):
            after = f" (the data after t = {(last_t - start_us) / 1e6:.3f} s are missing)" if last_t is not None else ""
            raise UlogError(f"{path}: truncated: a {chr(kind)!r} message at byte {offset} needs {size} bytes, "
                            f"the file ends {len(data) - offset - 3} bytes later{after}")
        if kind == ord("D") and size >= 10:
            last_t = struct.unpack_from("<Q", data, offset + 5)[0]
        offset = end
    if offset != len(data):
        raise UlogError(f"{path}: truncated: {len(data) - offset} bytes of a message header at the end")


def open_ulog(path: str | os.PathLike, topics: list[str] | None = None) -> ULog:
    """The parsed log (only `topics` when given), or UlogError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise UlogError(f"{path}: no such file")
    check_framing(path)
    try:
        log = ULog(str(path), topics)
    except (ULogException, ValueError, struct.error, IndexError, KeyError) as exc:
        raise UlogError(f"{path}: not a readable ULog file: {exc}") from None
    if log.file_corruption:
        raise UlogError(f"{path}: corrupt or truncated (pyulog found no valid message after the definitions)")
    return log


def topic(log: ULog, path: str | os.PathLike, name: str) -> dict[str, np.ndarray]:
    """Instance 0 of topic `name` as field -> array, or UlogError naming the missing topic."""
    for d in log.data_list:
        if d.name == name and d.multi_id == 0:
            if len(d.data["timestamp"]) == 0:
                break
            return d.data
    have = sorted({d.name for d in log.data_list})
    raise UlogError(f"{path}: topic {name} missing (the log has {len(have)} topics"
                    + (f": {', '.join(have[:8])}{', ...' if len(have) > 8 else ''})" if have else ")"))


def has_topic(log: ULog, name: str) -> bool:
    return any(d.name == name and d.multi_id == 0 and len(d.data["timestamp"]) for d in log.data_list)


def vector(data: dict[str, np.ndarray], name: str, n: int) -> np.ndarray:
    """(len, n) float64 of the array field `name[0]` .. `name[n-1]`."""
    return np.column_stack([data[f"{name}[{i}]"] for i in range(n)]).astype(np.float64)


def columns(data: dict[str, np.ndarray], *names: str) -> np.ndarray:
    """(len, k) float64 of the scalar fields `names`."""
    return np.column_stack([data[name] for name in names]).astype(np.float64)
