"""A ULog file writer, byte for byte as PX4's format spec (docs.px4.io, dev_log/ulog_file_format, version 1).

pyulog (1.3) can only write back a log it has parsed (`ULog.write_ulog`, one `struct.pack` per field and
sample); it has no API to build a log, so this is the small writer: every topic is a numpy structured array
whose packed layout is the topic's format message, so a data message is a header plus one record's bytes.

Layout written: header (magic, version 1, start timestamp), flag bits (no incompatible flags), info messages,
formats, initial parameters, then the data section in timestamp order: subscriptions ('A'), data ('D') and
logged strings ('L'). The whole file is written to `<path>.tmp` and renamed, so a reader never sees half a log.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavlink_bridge.files import write_replacing

MAGIC = b"ULog\x01\x12\x35"
FILE_VERSION = 1
# ULog field type -> numpy dtype (little endian, as PX4 writes on every target it runs on).
TYPES = {"int8_t": "<i1", "uint8_t": "<u1", "int16_t": "<i2", "uint16_t": "<u2", "int32_t": "<i4",
         "uint32_t": "<u4", "int64_t": "<i8", "uint64_t": "<u8", "float": "<f4", "double": "<f8", "bool": "<u1",
         "char": "S1"}
# Logged-string levels: the ASCII digits of the syslog levels (pyulog `MessageLogging.log_level_str`).
LEVELS = {"EMERG": ord("0"), "ALERT": ord("1"), "CRITICAL": ord("2"), "ERROR": ord("3"), "WARN": ord("4"),
          "NOTICE": ord("5"), "INFO": ord("6"), "DEBUG": ord("7"), "TRACE": ord("7")}


@dataclass(frozen=True)
class Topic:
    """A uORB message format: (type, name, array length or 0) fields, `uint64_t timestamp` [us] first."""

    name: str
    fields: tuple[tuple[str, str, int], ...]

    def __post_init__(self) -> None:
        if self.fields[:1] != (("uint64_t", "timestamp", 0),):
            raise ValueError(f"ULog topic {self.name}: the first field must be uint64_t timestamp")

    @property
    def dtype(self) -> np.dtype:
        return np.dtype([(name, TYPES[kind], (n,)) if n else (name, TYPES[kind]) for kind, name, n in self.fields])

    def format_message(self) -> bytes:
        text = "".join(f"{kind}[{n}] {name};" if n else f"{kind} {name};" for kind, name, n in self.fields)
        return f"{self.name}:{text}".encode()


def _message(kind: str, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise ValueError(f"ULog message {kind!r}: {len(payload)} bytes, at most 65535")
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _key_value(type_name: str, key: str, value: bytes) -> bytes:
    k = f"{type_name} {key}".encode()
    return struct.pack("<B", len(k)) + k + value


@dataclass
class ULogWriter:
    """Collects a log in memory; `write(path)` puts it on disk atomically."""

    start_us: int = 0
    _infos: list[bytes] = field(default_factory=list)
    _params: list[bytes] = field(default_factory=list)
    _topics: list[tuple[Topic, np.ndarray]] = field(default_factory=list)
    _strings: list[tuple[int, bytes]] = field(default_factory=list)

    def info(self, key: str, value: str | int) -> None:
        """An information message: a string (char[len]) or an int32_t."""
        if isinstance(value, str):
            raw = value.encode()
            self._infos.append(_message("I", _key_value(f"char[{len(raw)}]", key, raw)))
        else:
            self._infos.append(_message("I", _key_value("int32_t", key, struct.pack("<i", value))))

    def parameter(self, name: str, value: float | int) -> None:
        """An initial parameter: int32_t for ints, float for the rest (PX4's two parameter types)."""
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            self._params.append(_message("P", _key_value("int32_t", name, struct.pack("<i", int(value)))))
        else:
            self._params.append(_message("P", _key_value("float", name, struct.pack("<f", float(value)))))

    def data(self, topic: Topic, rows: np.ndarray) -> None:
        """All samples of one topic (instance 0): a structured array of `topic.dtype`, timestamps non-decreasing."""
        rows = np.asarray(rows, dtype=topic.dtype)
        ts = rows["timestamp"]
        if len(ts) > 1 and np.any(np.diff(ts.astype(np.int64)) < 0):
            raise ValueError(f"ULog topic {topic.name}: timestamps go backwards")
        self._topics.append((topic, rows))

    def log(self, t_us: int, text: str, level: str = "INFO") -> None:
        """A logged string (PX4's `PX4_INFO` and friends; here STATUSTEXT and the app's events)."""
        payload = struct.pack("<BQ", LEVELS.get(level.upper(), LEVELS["INFO"]), int(t_us)) + text.encode()
        self._strings.append((int(t_us), _message("L", payload)))

    @property
    def messages(self) -> int:
        """Logged strings so far."""
        return len(self._strings)

    def to_bytes(self) -> bytes:
        out = [MAGIC, struct.pack("<BQ", FILE_VERSION, self.start_us),
               _message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))]   # compat, incompat flags, no appended data
        out += self._infos
        out += [_message("F", topic.format_message()) for topic, _ in self._topics]
        out += self._params
        out += [_message("A", struct.pack("<BH", 0, msg_id) + topic.name.encode())
                for msg_id, (topic, _) in enumerate(self._topics)]
        out += self._data_section()
        return b"".join(out)

    def _data_section(self) -> list[bytes]:
        """Data and string messages merged in timestamp order (stable: a topic's rows keep their order)."""
        times, items = [], []
        for msg_id, (topic, rows) in enumerate(self._topics):
            head = struct.pack("<HBH", rows.dtype.itemsize + 2, ord("D"), msg_id)
            raw = rows.tobytes()
            size = rows.dtype.itemsize
            items += [head + raw[i:i + size] for i in range(0, len(raw), size)]
            times.append(rows["timestamp"].astype(np.int64))
        items += [message for _, message in self._strings]
        times.append(np.array([t for t, _ in self._strings], dtype=np.int64))
        order = np.argsort(np.concatenate(times) if times else np.empty(0), kind="stable")
        return [items[i] for i in order]

    def write(self, path: str | os.PathLike) -> Path:
        """The log, whole, at `path` (a temporary file renamed over an absent or regular file only:
        mavlink_bridge.files.write_replacing)."""
        path = Path(path)
        write_replacing(path, self.to_bytes(), "ULog", fsync=False)
        return path
