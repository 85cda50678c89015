"""MAVLink 2 wire format over pymavlink's generated `common` dialect: payload packing and unpacking, no state.

This module is the one place the dialect is imported (`pymavlink.dialects.v20.common`, imported directly so no
MAVLINK20 environment variable is involved). The typed messages are pymavlink's `MAVLink_*_message` classes;
what this module adds is a per-message table (`MessageSpec`) built once at import from the generated class
attributes (`ordered_fieldnames`, `orders`, `lengths`, `unpacker`, `crc_extra`; about 25 ms for the ~230
messages), so packing and unpacking do no per-call bookkeeping (pymavlink's `decode` recomputes `sum(lengths)`
and walks every field on every message). The Link does the framing, CRC and signing itself.

Wire format (pymavlink `generator/mavgen_python.py`, mavlink `mavlink_helpers.h`):
  0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes LE) | payload | CRC16 | signature?
  The CRC is CRC-16/MCRF4XX (X.25) over everything after the magic byte, then the message's CRC_EXTRA byte.
  Trailing zero bytes of the payload are not sent (at least one byte stays); the receiver pads with zeros.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from operator import itemgetter
from typing import Any, Callable

from fastcrc.crc16 import mcrf4xx   # pymavlink's own CRC backend (a pymavlink requirement)
from pymavlink.dialects.v20 import common as mavlink

MAVLinkMessage = mavlink.MAVLink_message

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_LEN = 10                 # magic .. msgid
HEADER_LEN_V1 = 6
CRC_LEN = 2
SIGNATURE_LEN = 13              # link_id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01             # the only incompat flag MAVLink 2 defines

HEADER = struct.Struct("<BBBBBBBHB")
CRC = struct.Struct("<H")


class EncodeError(ValueError):
    """A message that cannot be put on the wire (unknown type, a field of the wrong type or out of range)."""


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """What packing and unpacking one message type needs, derived once from its generated class."""

    cls: type
    msgid: int
    name: str
    crc_extra: int
    size: int                                   # untrimmed payload length [bytes]
    unpacker: struct.Struct
    wire_values: Callable[[Any], tuple | None]  # message -> struct values in wire order; None: bad array length
    to_args: Callable[[tuple], Any]             # unpacked tuple -> constructor arguments (fieldnames order)

    def pack(self, msg: MAVLinkMessage) -> bytes:
        """The untrimmed payload of `msg`; EncodeError names the message and what is wrong."""
        try:
            values = self.wire_values(msg)
            if values is None:
                raise EncodeError(f"{self.name}: an array field has the wrong number of elements")
            return self.unpacker.pack(*values)
        except (struct.error, OverflowError, AttributeError, IndexError, TypeError) as exc:
            raise EncodeError(f"{self.name}: {exc}") from None

    def unpack(self, payload: bytes) -> MAVLinkMessage:
        """A message from a (possibly trimmed) payload; the header attributes are the caller's to set."""
        if len(payload) != self.size:
            payload = payload[: self.size].ljust(self.size, b"\0")
        return self.cls(*self.to_args(self.unpacker.unpack(payload)))


def _wire_values(cls: type) -> Callable[[Any], tuple | None]:
    """`m -> (m.a, m.q[0], m.q[1], ...)` in wire order, generated per class as mavgen generates pymavlink's own
    pack() (generator/mavgen_python.py), plus a length check on each array (pymavlink ignores extra elements).

    pymavlink >= 2.4.50 keeps a char[N] field's bytes in `_<name>_raw` and a decoded str in `<name>`; its pack()
    sends the raw bytes, and so do we."""
    init_names = cls.__init__.__code__.co_names
    values, checks = [], []
    for name, n in zip(cls.ordered_fieldnames, cls.lengths):
        attr = f"_{name}_raw" if f"_{name}_raw" in init_names else name
        if n == 1:
            values.append(f"m.{attr}")
        else:
            values.extend(f"m.{attr}[{k}]" for k in range(n))
            checks.append(f"len(m.{attr}) == {n}")
    source = f"lambda m: ({', '.join(values)},)"
    if checks:
        source += f" if {' and '.join(checks)} else None"
    return eval(source, {})     # names are identifiers from the MAVLink XML, already code in pymavlink


def _to_args(cls: type) -> Callable[[tuple], Any]:
    """Unpacked struct tuple (wire order, arrays expanded) -> constructor arguments (XML order)."""
    lengths = cls.lengths
    starts = [sum(lengths[:k]) for k in range(len(lengths))]
    plan = [(starts[o], lengths[o]) for o in cls.orders]           # per constructor argument: where, how many
    char_fields = {cls.ordered_fieldnames.index(name) for name, typ in zip(cls.fieldnames, cls.fieldtypes)
                   if typ == "char"}
    if all(n == 1 for _, n in plan) and not char_fields:
        if len(plan) == 1:
            only = plan[0][0]
            return lambda t: (t[only],)
        return itemgetter(*(s for s, _ in plan))
    strings = {i for i, o in enumerate(cls.orders) if o in char_fields}

    def convert(t: tuple) -> list:
        args = [t[s] if n == 1 else list(t[s:s + n]) for s, n in plan]
        for i in strings:
            args[i] = args[i].rstrip(b"\0")     # char[N] fields are NUL padded on the wire
        return args
    return convert


def _spec(cls: type) -> MessageSpec:
    return MessageSpec(cls=cls, msgid=cls.id, name=cls.msgname, crc_extra=cls.crc_extra, size=cls.unpacker.size,
                       unpacker=cls.unpacker, wire_values=_wire_values(cls), to_args=_to_args(cls))


SPECS: dict[int, MessageSpec] = {msgid: _spec(cls) for msgid, cls in mavlink.mavlink_map.items()}
SPECS_BY_CLASS: dict[type, MessageSpec] = {spec.cls: spec for spec in SPECS.values()}   # `id` can be a field name


def frame_crc(after_magic: bytes, crc_extra: int) -> int:
    """X.25 CRC over header (without the magic byte) and payload, then CRC_EXTRA (mavlink_finalize_message)."""
    return mcrf4xx(bytes((crc_extra,)), mcrf4xx(after_magic))


def trim(payload: bytes) -> bytes:
    """MAVLink 2 payload truncation: drop trailing zero bytes, keep at least one (mavlink `_mav_trim_payload`)."""
    trimmed = payload.rstrip(b"\0")
    return trimmed if trimmed else payload[:1]


def result_name(result: int) -> str:
    """'MAV_RESULT_DENIED' for 2; 'MAV_RESULT 42' for a value the dialect does not define."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


def command_name(command: int) -> str:
    """'MAV_CMD_COMPONENT_ARM_DISARM' for 400; 'MAV_CMD 12345' for a value the dialect does not define."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def register_message(cls: type) -> MessageSpec:
    """Add a message class the generated dialect lacks (same class attributes as pymavlink's generated ones), so
    that Link encodes and decodes it like any other; returns its spec."""
    spec = _spec(cls)
    SPECS[spec.msgid] = spec
    SPECS_BY_CLASS[cls] = spec
    return spec
