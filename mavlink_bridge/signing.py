"""MAVLink 2 message signing: key files, signing outgoing frames, verifying incoming ones. No I/O but the key file.

Wire format (pymavlink `mavgen_python.py`, mavlink `mavlink_helpers.h`): a signed frame has incompat flag 0x01 and
a 13-byte trailer link_id (1) | timestamp (6, little-endian, 10 us units since 2015-01-01 00:00 UTC) | signature
(6) = SHA-256(key | frame from the magic byte through the timestamp)[:6].

Acceptance rules, in the order of the mavlink C library (`mavlink_signature_check`):
  1. the signature must match (checked first, so a forged frame cannot move any stream's timestamp; pymavlink
     stores the timestamp before comparing the signature);
  2. per stream (link_id, sysid, compid) the timestamp must be newer than the last accepted one (replay);
  3. a stream seen for the first time may lag our own timestamp by at most 60 s (6,000,000 units).
Unsigned frames are accepted only for the message ids in `allow_unsigned`, and only when they are truly unsigned
(incompat flag clear): the Link decides that from the header itself, never through pymavlink's
allow_unsigned_callback, which pymavlink also calls for badly signed and replayed frames.
"""
from __future__ import annotations

import enum
import hashlib
import os
import stat
import time
from pathlib import Path

from mavlink_bridge.codec import mavlink

KEY_LEN = 32
SIGNING_EPOCH_UNIX_S = 1420070400            # 2015-01-01 00:00:00 UTC
TIMESTAMP_UNITS_PER_S = 100_000              # 10 us
NEW_STREAM_MAX_LAG = 60 * TIMESTAMP_UNITS_PER_S   # 6000 * 1000 in mavlink_signature_check
# The unsigned allow-list this project uses. PX4 (PR #25284, docs/en/mavlink/message_signing.md) also lets
# ADSB_VEHICLE and COLLISION through; pass `allow_unsigned=` to widen it.
UNSIGNED_ALLOWLIST = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file and the problem."""


class Verdict(enum.Enum):
    """Outcome of checking one signed frame; the values are the LinkStats counter names."""

    OK = "ok"
    BAD_SIGNATURE = "bad_signatures"
    REPLAYED = "replayed"
    STALE_STREAM = "stale_streams"


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte key in `path` (32 raw bytes, or 64 hex characters with optional whitespace).

    Like ssh with private keys, a file that group or others may read or write is refused.
    """
    path = Path(path)
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
        data = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read signing key: {exc.strerror}") from None
    if mode & 0o077:
        raise SigningKeyError(f"{path}: permissions {mode:04o} are too open, the signing key must be readable by "
                              f"its owner only (chmod 600 {path})")
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except ValueError:
            pass
    raise SigningKeyError(f"{path}: expected a signing key of {KEY_LEN} raw bytes or {2 * KEY_LEN} hex characters, "
                          f"got {len(data)} bytes")


def write_key(path: str | os.PathLike, key: bytes) -> None:
    """Write `key` to a new file as 64 hex characters, readable by the owner only."""
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"{path}: a signing key has {KEY_LEN} bytes, got {len(key)}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def now_timestamp() -> int:
    """The current signing timestamp [10 us since 2015-01-01 UTC]."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)


class Signer:
    """Signing state of one link: key, our link id and timestamp, the last timestamp of every signed stream."""

    def __init__(self, key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                 allow_unsigned: frozenset[int] = UNSIGNED_ALLOWLIST, timestamp: int | None = None):
        if len(key) != KEY_LEN:
            raise SigningKeyError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {link_id}")
        self.key = bytes(key)
        self.link_id = link_id
        self.sign_outgoing = sign_outgoing
        self.allow_unsigned = frozenset(allow_unsigned)
        self.timestamp = now_timestamp() if timestamp is None else int(timestamp)   # next one we sign with
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}

    def signature_block(self, frame: bytes) -> bytes:
        """The 13-byte trailer for `frame` (header with the signed flag set, payload, CRC)."""
        head = bytes((self.link_id,)) + self.timestamp.to_bytes(6, "little")
        self.timestamp += 1     # one tick per packet sent (mavlink_sign_packet)
        return head + hashlib.sha256(self.key + frame + head).digest()[:6]

    def verify(self, frame: bytes, sysid: int, compid: int) -> Verdict:
        """Check a whole signed frame (trailer included); on OK the stream's timestamp moves forward."""
        if hashlib.sha256(self.key + frame[:-6]).digest()[:6] != frame[-6:]:
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self.stream_timestamps.get(stream)
        if last is None:
            if timestamp + NEW_STREAM_MAX_LAG < self.timestamp:
                return Verdict.STALE_STREAM
        elif timestamp <= last:
            return Verdict.REPLAYED
        self.stream_timestamps[stream] = timestamp
        if timestamp > self.timestamp:
            self.timestamp = timestamp      # never sign with a timestamp older than one we have seen
        return Verdict.OK
