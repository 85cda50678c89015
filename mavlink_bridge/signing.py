"""MAVLink 2 message signing: key files, signing outgoing frames, verifying incoming ones. No I/O but the key file.

Wire format (pymavlink `mavgen_python.py`, mavlink `mavlink_helpers.h`): a signed frame has incompat flag 0x01 and
a 13-byte trailer link_id (1) | timestamp (6, little-endian, 10 us units since 2015-01-01 00:00 UTC) | signature
(6) = SHA-256(key | frame from the magic byte through the timestamp)[:6].

Acceptance rules (https://mavlink.io/en/guide/message_signing.html, in the order of the mavlink C library's
`mavlink_signature_check` where it has the rule):
  1. the signature must match (checked first, so a forged frame cannot move any stream's timestamp; pymavlink
     stores the timestamp before comparing the signature);
  2. the timestamp may lag our local timestamp by at most 60 s (REPLAY_WINDOW, the spec's "one minute"), where the
     local timestamp is the wall clock, or the newest timestamp signed or accepted if that is later (the spec's
     "greater of the system time and the stored timestamp"). The C library checks this only for a new stream and
     against its own counter, which lags the clock: issue 17 replayed a frame 145 s old through that gap;
  3. a stream (sender link id, sysid, compid) arrives on one link of this process only, and a (sysid, compid)
     sends on one link id per local link: a frame sniffed on one link and replayed to another, or a plant's
     ground-station HEARTBEAT replayed to its offboard client, is `wrong_link`;
  4. per stream the timestamp must be newer than the last one accepted on any link of the process (replay);
  5. freshness (issue 28): when the Signer has a `freshness` window, a frame signed longer ago than that on our
     wall clock is `late` (a relay or a host on the path holding frames back). Real-time flights use
     FRESHNESS_REALTIME_S; lockstep runs have no wall-clock window (the plant does not advance without a setpoint,
     and a compile or a loaded machine may stall either process for seconds), their freshness is the simulated
     time a setpoint echoes (sitl_plant.server). Checked after the signature, before the replay table, so a late
     frame moves no stream forward.
The replay table (SigningStreams) is one per process: every Signer of the process is given the same one. Nothing
is persisted: after a restart the 60 s window is what refuses old frames (docs/security.md says what that leaves).
Unsigned frames are accepted only for the message ids in `allow_unsigned`, and only when they are truly unsigned
(incompat flag clear): the Link decides that from the header itself, never through pymavlink's
allow_unsigned_callback, which pymavlink also calls for badly signed and replayed frames.
"""
from __future__ import annotations

import enum
import hashlib
import math
import os
import stat
import time
from collections.abc import Callable
from pathlib import Path

from mavlink_bridge.codec import mavlink
from mavlink_bridge.files import InputFileError, read_input

KEY_LEN = 32
MAX_KEY_FILE_BYTES = 4096       # 64 hex digits and a newline, with room for comments or CRLF; /dev/zero is refused
SIGNING_EPOCH_UNIX_S = 1420070400            # 2015-01-01 00:00:00 UTC
TIMESTAMP_UNITS_PER_S = 100_000              # 10 us
REPLAY_WINDOW = 60 * TIMESTAMP_UNITS_PER_S        # the spec's one minute; 6000 * 1000 in mavlink_signature_check
# How long a signed frame may have been under way, real time (docs/security.md, "Fresh signatures"): 12 control
# periods at the app's 250 Hz and 12 plant ticks. A held-back setpoint does its harm in tenths of a second (issue 28:
# 0.4 s tilted the vehicle past 60 deg), while loopback delivers in tens of microseconds; the rest is room for a
# process that the scheduler kept off the CPU (a loaded 2-core machine: refused frames are counted, not fatal).
FRESHNESS_REALTIME_S = 0.05
# The unsigned allow-list this project uses. PX4 (PR #25284, docs/en/mavlink/message_signing.md) also lets
# ADSB_VEHICLE and COLLISION through; pass `allow_unsigned=` to widen it.
UNSIGNED_ALLOWLIST = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file and the problem."""


class Verdict(enum.Enum):
    """Outcome of checking one signed frame; the values are the LinkStats counter names."""

    OK = "ok"
    BAD_SIGNATURE = "bad_signatures"
    STALE = "stale"                     # more than REPLAY_WINDOW behind the local timestamp
    LATE = "late"                       # signed longer ago than the freshness window, on our wall clock
    WRONG_LINK = "wrong_link"           # its stream belongs to another link of this process
    REPLAYED = "replayed"


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte key in `path` (32 raw bytes, or 64 hex characters with optional whitespace).

    Like ssh with private keys, a file that group or others may read or write is refused.
    """
    path = Path(path)
    try:
        data = read_input(path, MAX_KEY_FILE_BYTES, "signing key")
        mode = stat.S_IMODE(path.stat().st_mode)
    except InputFileError as exc:
        raise SigningKeyError(str(exc)) from None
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


Stream = tuple[int, int, int]        # (sender link id, sysid, compid)


class SigningStreams:
    """The replay table of one process, shared by all its links (the C library's one mavlink_signing_streams_t):
    the last timestamp of every stream and the local link it belongs to. Local links are named by the link id
    they sign with, so two Signers of one table must have different link ids."""

    def __init__(self) -> None:
        self.last: dict[Stream, int] = {}                     # newest accepted timestamp [10 us]
        self.local_link: dict[Stream, int] = {}               # the local link the stream arrives on
        self.sender_link: dict[tuple[int, int, int], int] = {}   # (local link, sysid, compid) -> sender link id
        self._links: set[int] = set()

    def register(self, local_link_id: int) -> None:
        if local_link_id in self._links:
            raise ValueError(f"link id {local_link_id} is already used by another link of this process")
        self._links.add(local_link_id)

    def check(self, local: int, stream: Stream, timestamp: int) -> Verdict:
        """Rules 3 and 4 for a frame with a good signature and a fresh timestamp; on OK the stream moves on."""
        link_id, sysid, compid = stream
        if (self.local_link.get(stream, local) != local
                or self.sender_link.get((local, sysid, compid), link_id) != link_id):
            return Verdict.WRONG_LINK
        last = self.last.get(stream)
        if last is not None and timestamp <= last:
            return Verdict.REPLAYED
        self.last[stream] = timestamp
        self.local_link[stream] = local
        self.sender_link[(local, sysid, compid)] = link_id
        return Verdict.OK


def signature_ok(key: bytes, frame: bytes) -> bool:
    """Whether the 6-byte signature closing a whole signed `frame` is the one `key` gives (no replay rules)."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


class Signer:
    """Signing state of one link: key, our link id and timestamp; the process's replay table `streams`.

    `clock` gives the wall clock as a signing timestamp (tests pass a fixed one); `freshness_s`, if given, is rule
    5's window [s] (None: no freshness check, only the 60 s replay window)."""

    def __init__(self, key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                 allow_unsigned: frozenset[int] = UNSIGNED_ALLOWLIST, timestamp: int | None = None,
                 streams: SigningStreams | None = None, clock: Callable[[], int] = now_timestamp,
                 freshness_s: float | None = None):
        if len(key) != KEY_LEN:
            raise SigningKeyError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {link_id}")
        self.key = bytes(key)
        self.link_id = link_id
        self.sign_outgoing = sign_outgoing
        self.allow_unsigned = frozenset(allow_unsigned)
        self.clock = clock
        if freshness_s is not None and not (math.isfinite(freshness_s) and freshness_s > 0):
            raise ValueError(f"freshness_s must be a positive number of seconds, got {freshness_s!r}")
        self.freshness_s = freshness_s
        self._freshness = None if freshness_s is None else int(freshness_s * TIMESTAMP_UNITS_PER_S)
        self.timestamp = clock() if timestamp is None else int(timestamp)   # the newest signed or accepted
        self.streams = SigningStreams() if streams is None else streams
        self.streams.register(link_id)

    def local_timestamp(self) -> int:
        """The wall clock, or the newest timestamp we signed or accepted if that is later [10 us]."""
        return max(self.clock(), self.timestamp)

    def signature_block(self, frame: bytes) -> bytes:
        """The 13-byte trailer for `frame` (header with the signed flag set, payload, CRC)."""
        self.timestamp = ts = self.local_timestamp() + 1     # at least one tick per packet (mavlink_sign_packet)
        head = bytes((self.link_id,)) + ts.to_bytes(6, "little")
        return head + hashlib.sha256(self.key + frame + head).digest()[:6]

    def verify(self, frame: bytes, sysid: int, compid: int) -> Verdict:
        """Check a whole signed frame (trailer included); on OK its stream's timestamp moves forward."""
        if not signature_ok(self.key, frame):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        if timestamp + REPLAY_WINDOW < self.local_timestamp():
            return Verdict.STALE
        if self._freshness is not None and timestamp + self._freshness < self.clock():
            return Verdict.LATE
        verdict = self.streams.check(self.link_id, (link_id, sysid, compid), timestamp)
        if verdict is Verdict.OK and timestamp > self.timestamp:
            self.timestamp = timestamp      # never sign with a timestamp older than one we have accepted
        return verdict
