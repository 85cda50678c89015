"""Altering real PX4 logs the way other PX4 releases differ from them, for the import tests (issue 27 item 4).

A ULog file is a 16-byte header and then messages: size (uint16), type (one byte), payload. Formats ('F') say a
topic's fields as "type name;" pairs; a subscription ('A') gives a topic its msg_id; data ('D') messages carry the
msg_id and the fields packed in format order. So a field is removed by cutting its bytes out of the format and
out of every data message of its topic, and a topic by dropping its subscription and data messages.
"""
from __future__ import annotations

import struct
from pathlib import Path

_SIZES = {"int8_t": 1, "uint8_t": 1, "bool": 1, "char": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4,
          "uint32_t": 4, "float": 4, "int64_t": 8, "uint64_t": 8, "double": 8}


def messages(data: bytes) -> list[tuple[int, bytes]]:
    """(type, payload) of every message after the header."""
    out, offset = [], 16
    while offset + 3 <= len(data):
        size, kind = struct.unpack_from("<HB", data, offset)
        out.append((kind, data[offset + 3:offset + 3 + size]))
        offset += 3 + size
    return out


def pack(header: bytes, msgs: list[tuple[int, bytes]]) -> bytes:
    return header + b"".join(struct.pack("<HB", len(p), k) + p for k, p in msgs)


def _fields(fmt: str) -> tuple[str, list[tuple[str, str]]]:
    name, _, rest = fmt.partition(":")
    return name, [tuple(f.split(" ", 1)) for f in rest.split(";") if f]


def _size(ftype: str, formats: dict[str, list]) -> int:
    base, _, count = ftype.partition("[")
    n = int(count.rstrip("]")) if count else 1
    if base in _SIZES:
        return _SIZES[base] * n
    return sum(_size(t, formats) for t, _ in formats[base]) * n


def without_field(src: Path, dst: Path, topic: str, field: str) -> None:
    """`src` with `field` of `topic` gone from its format and from every data message of the topic."""
    data = src.read_bytes()
    msgs = messages(data)
    formats = {}
    for kind, p in msgs:
        if kind == ord("F"):
            name, fields = _fields(p.decode())
            formats[name] = fields
    fields = formats[topic]
    offset = 0
    for ftype, fname in fields:
        if fname == field:
            cut = (offset, offset + _size(ftype, formats))
            break
        offset += _size(ftype, formats)
    else:
        raise KeyError(f"{topic} has no field {field}")
    ids = set()
    out = []
    for kind, p in msgs:
        if kind == ord("F") and p.decode().startswith(topic + ":"):
            p = (topic + ":" + "".join(f"{t} {n};" for t, n in fields if n != field)).encode()
        elif kind == ord("A"):
            msg_id = struct.unpack_from("<H", p, 1)[0]
            if p[3:].decode() == topic:
                ids.add(msg_id)
        elif kind == ord("D") and struct.unpack_from("<H", p, 0)[0] in ids:
            body = p[2:]
            p = p[:2] + body[:cut[0]] + body[cut[1]:]
        out.append((kind, p))
    dst.write_bytes(pack(data[:16], out))


def without_topic(src: Path, dst: Path, topic: str) -> None:
    """`src` without the subscription and the data messages of `topic` (its format stays, as in a log that
    defined it but never logged it)."""
    data = src.read_bytes()
    ids, out = set(), []
    for kind, p in messages(data):
        if kind == ord("A") and p[3:].decode() == topic:
            ids.add(struct.unpack_from("<H", p, 1)[0])
            continue
        if kind == ord("D") and struct.unpack_from("<H", p, 0)[0] in ids:
            continue
        out.append((kind, p))
    dst.write_bytes(pack(data[:16], out))


def truncated(src: Path, dst: Path, fraction: float) -> None:
    data = src.read_bytes()
    dst.write_bytes(data[:int(len(data) * fraction)])
