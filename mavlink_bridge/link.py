"""The MAVLink link without I/O, after h11's Connection: datagram bytes in -> messages and link events out;
messages in -> bytes out. No socket, clock or thread inside.

`Link.receive_datagram(data)` never raises on bad input: garbage is counted in `Link.stats` and dropped, and the
link stays usable. `Link.encode(msg)` either returns the frame or raises EncodeError before changing any state.

How a datagram is read (one pass over the bytes, no byte-by-byte parser state):
  - bytes that start no frame (neither 0xFD nor 0xFE) are skipped up to the next magic byte: one `junk` count;
  - a MAVLink 1 frame (0xFE) is skipped whole: `mavlink1` (PX4 speaks MAVLink 2 unless told otherwise);
  - a header with an incompat flag other than SIGNED: `bad_headers`, and the scan resumes at the next byte;
  - a frame longer than what is left of the datagram: `truncated`, and the rest of the datagram is dropped
    (unlike PX4's stream parser, frames never continue across datagrams);
  - an unknown message id: `unknown_ids` (its CRC cannot be checked without the dialect's CRC_EXTRA);
  - a CRC mismatch: `crc_failures`; then the signing checks (see signing.py), then sequence tracking;
  - after MAX_FRAMES_PER_DATAGRAM frames the rest of the datagram is dropped: one `capped` count.

A frame identical to the previous one of its stream (same sequence number, same bytes) is a network duplicate
only if it arrives within DUPLICATE_WINDOW_S of it; later, it is a restarted sender (a one-shot client sends
sequence 0 and the same COMMAND_LONG every run) and is delivered (`restarts`). The clock is injected (`clock=`).
"""
from __future__ import annotations

import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields

from mavlink_bridge.codec import (CRC, CRC_LEN, HEADER, HEADER_LEN, HEADER_LEN_V1, IFLAG_SIGNED, MAGIC_V1, MAGIC_V2,
                                  SIGNATURE_LEN, SPECS, SPECS_BY_CLASS, EncodeError, MAVLinkMessage, frame_crc,
                                  mavlink, trim)
from mavlink_bridge.signing import Signer, Verdict, signature_ok

# PX4 POSIX reads UDP into `uint8_t buf[1600 * 5]` (mavlink_receiver.cpp Run()), so longer datagrams never
# reach its parser whole; we count them as `oversized` and drop them.
MAX_DATAGRAM_LEN = 8000
# The most frames handled from one datagram. The largest one either side sends is the plant's burst of every
# telemetry stream at once (19 frames, sitl_plant.telemetry.BUILDERS); 32 leaves room for that, while one 7,994-byte
# datagram of 571 PARAM_REQUEST_LIST frames (issue 17) costs at most 32 requests.
MAX_FRAMES_PER_DATAGRAM = 32
# A copy the network (or the plant's link impairments: delay jitter plus reordering, tens of ms) delivers twice
# arrives within this of the first; a restarted client (a new process: Python and pymavlink start in > 0.2 s)
# cannot send again that soon.
DUPLICATE_WINDOW_S = 0.1
_HEADER_V1_PLUS_CRC = HEADER_LEN_V1 + CRC_LEN
_MAVLinkHeader = mavlink.MAVLink_header


def starts_with_frame(data: bytes, key: bytes | None = None) -> bool:
    """True if `data` opens with a whole MAVLink 2 frame of a known message whose CRC checks (and, given the
    signing `key`, whose signature does): what a MAVLink peer's datagram looks like, unlike junk. An endpoint
    latches its partner only on such a datagram (UdpEndpoint `latch_when`), so junk sent before the vehicle
    speaks cannot take the link. Replay and sequence rules are Link's, once a partner is latched."""
    n = len(data)
    if n < HEADER_LEN + CRC_LEN or data[0] != MAGIC_V2 or data[2] & ~IFLAG_SIGNED:
        return False
    crc_at = HEADER_LEN + data[1]
    signed = bool(data[2] & IFLAG_SIGNED)
    end = crc_at + CRC_LEN + (SIGNATURE_LEN if signed else 0)
    spec = SPECS.get(data[7] | data[8] << 8 | data[9] << 16)
    if end > n or spec is None or frame_crc(data[1:crc_at], spec.crc_extra) != (data[crc_at] | data[crc_at + 1] << 8):
        return False
    if key is None:
        return True
    return signed and signature_ok(key, data[:end])


@dataclass(frozen=True, slots=True)
class MessagesLost:
    """A sequence gap: `count` frames of stream (sysid, compid) never arrived before the current one."""

    sysid: int
    compid: int
    count: int


@dataclass(frozen=True, slots=True)
class FrameRejected:
    """A well-formed frame refused by the signing rules; `reason` is the LinkStats counter it went to."""

    reason: str         # one of LinkStats.SIGNING_REFUSALS
    msgid: int
    sysid: int
    compid: int


LinkEvent = MessagesLost | FrameRejected


class StreamStats:
    """Receive statistics of one (sysid, compid) stream."""

    __slots__ = ("received", "lost", "duplicates", "restarts", "last_seq", "_last_frame", "_last_t")

    def __init__(self, seq: int, frame: bytes, t: float):
        self.received = 1
        self.lost = 0
        self.duplicates = 0
        self.restarts = 0
        self.last_seq = seq
        self._last_frame = frame
        self._last_t = t           # when the last frame arrived [s, the Link's clock]

    def __repr__(self) -> str:
        return (f"StreamStats(received={self.received}, lost={self.lost}, duplicates={self.duplicates}, "
                f"restarts={self.restarts}, last_seq={self.last_seq})")


@dataclass(slots=True)
class LinkStats:
    """Counters of one Link. Everything in ERROR_COUNTERS is input that was dropped."""

    datagrams_in: int = 0
    bytes_in: int = 0
    messages_received: int = 0      # delivered to the caller
    messages_sent: int = 0
    bytes_out: int = 0
    lost: int = 0                   # sequence gaps, summed over streams
    duplicates: int = 0             # a frame identical to the previous one of its stream, just after it (dropped)
    restarts: int = 0               # a stream that started again at sequence 0 (a restarted sender; not an error)
    junk: int = 0                   # runs of bytes that start no frame
    truncated: int = 0
    bad_headers: int = 0            # unknown incompat flags
    mavlink1: int = 0
    oversized: int = 0              # datagrams longer than MAX_DATAGRAM_LEN
    capped: int = 0                 # datagrams cut after MAX_FRAMES_PER_DATAGRAM frames (the rest dropped)
    unknown_ids: int = 0
    crc_failures: int = 0
    decode_errors: int = 0          # CRC fine but the payload does not unpack (not seen with a sane peer)
    unsigned_refused: int = 0
    bad_signatures: int = 0
    replayed: int = 0
    stale: int = 0                  # signed more than 60 s before our clock
    late: int = 0                   # signed longer ago than the freshness window (signing.py rule 5)
    wrong_link: int = 0             # a signed stream that belongs to another link (signing.py rule 3)
    unsigned_accepted: int = 0      # allow-listed unsigned frames on a signed link (not an error)
    streams: dict[tuple[int, int], StreamStats] = field(default_factory=dict)

    ERROR_COUNTERS = ("duplicates", "junk", "truncated", "bad_headers", "mavlink1", "oversized", "capped",
                      "unknown_ids",
                      "crc_failures", "decode_errors", "unsigned_refused", "bad_signatures", "replayed", "stale",
                      "late", "wrong_link")
    SIGNING_REFUSALS = ("unsigned_refused", "bad_signatures", "replayed", "stale", "late", "wrong_link")

    @property
    def errors(self) -> int:
        """All dropped input, of every kind."""
        return sum(getattr(self, name) for name in self.ERROR_COUNTERS)

    @property
    def signing_refusals(self) -> int:
        """Well-formed frames refused by the signing rules."""
        return sum(getattr(self, name) for name in self.SIGNING_REFUSALS)

    def as_dict(self) -> dict[str, int]:
        """The counters (not the per-stream table), e.g. for logging."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "streams"}


class Link:
    """One MAVLink 2 link: our ids and sequence number, optional signing, receive statistics."""

    def __init__(self, sysid: int, compid: int, *, signer: Signer | None = None,
                 max_datagram_len: int = MAX_DATAGRAM_LEN, max_frames: int = MAX_FRAMES_PER_DATAGRAM,
                 clock: Callable[[], float] = time.monotonic):
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"MAVLink ids must be sysid 1..255 and compid 0..255, got {sysid}/{compid}")
        self.sysid = sysid
        self.compid = compid
        self.signer = signer
        self.max_datagram_len = max_datagram_len
        self.max_frames = max_frames
        self.clock = clock                  # [s], for telling a duplicate from a restarted sender
        self.stats = LinkStats()
        self._seq = 0

    # --- sending -----------------------------------------------------------------------------------------------
    def encode(self, msg: MAVLinkMessage) -> bytes:
        """The MAVLink 2 frame of `msg` from our ids, signed when the signer says so; advances the sequence."""
        spec = SPECS_BY_CLASS.get(type(msg))
        if spec is None:
            raise EncodeError(f"{type(msg).__name__} is not a message of the MAVLink common dialect")
        payload = trim(spec.pack(msg))
        signer = self.signer
        flags = IFLAG_SIGNED if signer is not None and signer.sign_outgoing else 0
        msgid = spec.msgid
        body = HEADER.pack(MAGIC_V2, len(payload), flags, 0, self._seq, self.sysid, self.compid,
                           msgid & 0xFFFF, msgid >> 16) + payload
        frame = body + CRC.pack(frame_crc(body[1:], spec.crc_extra))
        if flags:
            frame += signer.signature_block(frame)
        self._seq = (self._seq + 1) & 0xFF
        stats = self.stats
        stats.messages_sent += 1
        stats.bytes_out += len(frame)
        return frame

    # --- receiving ---------------------------------------------------------------------------------------------
    def receive_datagram(self, data: bytes | bytearray | memoryview) -> list[MAVLinkMessage | LinkEvent]:
        """Every message in one datagram, in order, with link events where they happened. Never raises on input."""
        stats = self.stats
        n = len(data)
        stats.datagrams_in += 1
        stats.bytes_in += n
        if n > self.max_datagram_len:
            stats.oversized += 1
            return []
        if type(data) is not bytes:
            data = bytes(data)
        out: list = []
        i = 0
        frames = 0
        while i < n:
            if frames == self.max_frames:
                stats.capped += 1
                break
            magic = data[i]
            if magic != MAGIC_V2:
                i = self._skip(data, i, n, magic)
                continue
            if n - i < HEADER_LEN:
                stats.truncated += 1
                break
            flags = data[i + 2]
            if flags & ~IFLAG_SIGNED:
                stats.bad_headers += 1
                i += 1
                continue
            crc_at = i + HEADER_LEN + data[i + 1]
            end = crc_at + CRC_LEN + (SIGNATURE_LEN if flags else 0)
            if end > n:
                stats.truncated += 1
                break
            self._frame(data, i, crc_at, end, flags, out)
            frames += 1
            i = end
        return out

    def _skip(self, data: bytes, i: int, n: int, magic: int) -> int:
        """Skip a MAVLink 1 frame or a run of junk; returns where scanning resumes."""
        stats = self.stats
        if magic == MAGIC_V1:
            if i + 1 < n and i + _HEADER_V1_PLUS_CRC + data[i + 1] <= n:
                stats.mavlink1 += 1
                return i + _HEADER_V1_PLUS_CRC + data[i + 1]
            stats.truncated += 1
            return n
        stats.junk += 1
        starts = [j for j in (data.find(b"\xfd", i), data.find(b"\xfe", i)) if j >= 0]
        return min(starts) if starts else n

    def _frame(self, data: bytes, i: int, crc_at: int, end: int, flags: int, out: list) -> None:
        """Check and decode one complete MAVLink 2 frame data[i:end], appending what it yields to `out`."""
        stats = self.stats
        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        spec = SPECS.get(msgid)
        if spec is None:
            stats.unknown_ids += 1
            return
        crc = data[crc_at] | data[crc_at + 1] << 8
        if frame_crc(data[i + 1:crc_at], spec.crc_extra) != crc:
            stats.crc_failures += 1
            return
        seq, sysid, compid = data[i + 4], data[i + 5], data[i + 6]
        frame = data[i:end]
        signed = False
        if self.signer is not None:
            refusal = self._signing_refusal(frame, flags, msgid, sysid, compid)
            if refusal is not None:
                setattr(stats, refusal, getattr(stats, refusal) + 1)
                out.append(FrameRejected(refusal, msgid, sysid, compid))
                return
            signed = bool(flags)
        key = (sysid, compid)
        stream = stats.streams.get(key)
        now = self.clock()
        if stream is not None and seq == stream.last_seq and frame == stream._last_frame:
            if now - stream._last_t <= DUPLICATE_WINDOW_S:
                stream.duplicates += 1
                stats.duplicates += 1
                return
        payload = data[i + HEADER_LEN:crc_at]
        try:
            msg = spec.unpack(payload)
        except (struct.error, TypeError, ValueError):
            stats.decode_errors += 1
            return
        msg._header = _MAVLinkHeader(msgid, flags, data[i + 3], data[i + 1], seq, sysid, compid)
        msg._msgbuf = frame
        msg._payload = payload
        msg._crc = crc
        if signed:
            msg._signed = True
            msg._link_id = frame[-SIGNATURE_LEN]
        if stream is None:
            stats.streams[key] = StreamStats(seq, frame, now)
        else:
            self._track(stream, key, seq, frame, now, out)
        stats.messages_received += 1
        out.append(msg)

    def _signing_refusal(self, frame: bytes, flags: int, msgid: int, sysid: int, compid: int) -> str | None:
        """None if the signing rules accept the frame, else the LinkStats counter of the refusal."""
        signer = self.signer
        if flags & IFLAG_SIGNED:        # a signed frame must verify, allow-listed or not
            verdict = signer.verify(frame, sysid, compid)
            return None if verdict is Verdict.OK else verdict.value
        if msgid in signer.allow_unsigned:
            self.stats.unsigned_accepted += 1
            return None
        return "unsigned_refused"

    def _track(self, stream: StreamStats, key: tuple[int, int], seq: int, frame: bytes, now: float,
               out: list) -> None:
        """Sequence bookkeeping: a gap of k frames is k lost, modulo 256 (PX4 update_rx_stats uses +255 on wrap,
        one short). A repeated seq with different content (a sender that never advances seq) is not loss, nor is
        sequence 0 after a silence longer than DUPLICATE_WINDOW_S (a restarted sender)."""
        expected = (stream.last_seq + 1) & 0xFF
        if seq == 0 and seq != expected and now - stream._last_t > DUPLICATE_WINDOW_S:
            stream.restarts += 1
            self.stats.restarts += 1
        elif seq != expected and seq != stream.last_seq:
            lost = (seq - expected) & 0xFF
            stream.lost += lost
            self.stats.lost += lost
            out.append(MessagesLost(key[0], key[1], lost))
        stream.received += 1
        stream.last_seq = seq
        stream._last_frame = frame
        stream._last_t = now
