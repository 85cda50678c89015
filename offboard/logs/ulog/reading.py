"""Reading a PX4 log with pyulog, with one-line errors: not a ULog, truncated, a topic it lacks.

pyulog reads a file cut inside its data section without complaint (it drops the cut message), so
`check_framing` walks the message headers itself: a file whose last message runs past its end was cut, and the
error says at which byte and after which time the data are missing. The walk is bounded (issue 28): the file is
mapped, not read into memory (a 2 GB file had peaked at 2.2 GB), larger than MAX_ULOG_BYTES is refused before it
is read, and a message of a type ULog does not define ends it at once (zeros behind a ULog header had run for
hours). pyulog resolves nested formats by recursion: a format that refers to itself is refused as damaged.
"""
from __future__ import annotations

import mmap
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


# Bounds (issue 28): a log larger than this is refused before it is read; real PX4 logs of long flights reach a few
# hundred MB. The framing walk maps the file (page cache, not the process's memory) and stops at the first message
# type ULog does not define, so a file of zeros behind a ULog header fails at its first message, not hours later.
MAX_ULOG_BYTES = 2 * 2**30
# The message types of the ULog format (PX4 docs/en/dev_log/ulog_file_format.md): flag bits, format, info, multi
# info, parameter, parameter default, add / remove logged message, data, logging, tagged logging, sync, dropout.
MESSAGE_TYPES = frozenset(b"BFIMPQARDLCSO")


def check_framing(path: Path) -> None:
    """UlogError if `path` is not a ULog, is larger than MAX_ULOG_BYTES, has a message of a type the format does
    not define, or ends inside a message (a cut file). Bounded memory (mmap) and time (one pass, early stops)."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise UlogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size > MAX_ULOG_BYTES:
            raise UlogError(f"{path}: {size:,} bytes, larger than the {MAX_ULOG_BYTES:,} bytes a log may have here")
        if size < HEADER_BYTES or f.read(len(MAGIC)) != MAGIC:
            raise UlogError(f"{path}: not a ULog file (no 'ULog' header)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            _walk(path, data, size)


def _walk(path: Path, data, size: int) -> None:
    start_us = struct.unpack_from("<Q", data, 8)[0]
    offset, last_t = HEADER_BYTES, None
    header = struct.Struct("<HB")
    while offset + 3 <= size:
        length, kind = header.unpack_from(data, offset)
        if kind not in MESSAGE_TYPES:
            raise UlogError(f"{path}: damaged: byte {offset} starts a message of type {kind:#04x}, which ULog does "
                            f"not define" + _after(last_t, start_us))
        end = offset + 3 + length
        if end > size:
            raise UlogError(f"{path}: truncated: a {chr(kind)!r} message at byte {offset} needs {length} bytes, "
                            f"the file ends {size - offset - 3} bytes later" + _after(last_t, start_us))
        if kind == 0x44 and length >= 10:          # 'D': msg_id (2), then the timestamp
            last_t = struct.unpack_from("<Q", data, offset + 5)[0]
        offset = end
    if offset != size:
        raise UlogError(f"{path}: truncated: {size - offset} bytes of a message header at the end")


def _after(last_t: int | None, start_us: int) -> str:
    return f" (the data after t = {(last_t - start_us) / 1e6:.3f} s are missing)" if last_t is not None else ""


def open_ulog(path: str | os.PathLike, topics: list[str] | None = None) -> ULog:
    """The parsed log (only `topics` when given), or UlogError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise UlogError(f"{path}: no such file")
    check_framing(path)
    try:
        log = ULog(str(path), topics)
    except RecursionError:
        raise UlogError(f"{path}: damaged: a message format refers to itself") from None
    except (ULogException, ValueError, struct.error, IndexError, KeyError, TypeError, UnicodeError,
            MemoryError) as exc:
        raise UlogError(f"{path}: not a readable ULog file: {type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:120] if str(exc) else 'no detail'}") from None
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
