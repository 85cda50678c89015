"""A thin asyncio UDP endpoint with PX4's partner semantics. Bytes only: the MAVLink is in Link.

Endpoint strings (as pymavlink / MAVSDK spell them; loopback unless a host is given):
  "14540", "udp:14540"           bind 127.0.0.1:14540
  "udp:HOST:PORT", "udpin:HOST:PORT", "udpin://HOST:PORT"   bind HOST:PORT
  "udpout:HOST:PORT", "udpout://HOST:PORT"                   client: an ephemeral local port that talks to HOST:PORT
A bound endpoint may be given a `remote` to send to before anyone has talked to it (PX4 sends from 14580 to
127.0.0.1:14540 straight away). Once a partner is known, replies go to the address datagrams come from.

Partner policies for bound endpoints (`Partner`):
  PINNED talk to the configured `remote` only (issue 28: each process talks to the peer it was configured for). The
        socket is connected to it when it opens, so the kernel drops every other sender from the first datagram on:
        a local process that speaks first cannot take the link, and a relay has nobody to relay to. The default of
        both our processes; the other policies are for clients whose port is not known in advance.
  PX4   PX4's rule (mavlink_receiver.cpp Run()): latch the first sender on a loopback address, or the first sender
        from any host once 3 s (PARTNER_LATCH_ANY_HOST_S) have passed since the endpoint opened; ignore input
        until then ("only start accepting messages once we're sure who we talk to"). After latching, datagrams
        from any other address are counted (`foreign_ignored`) and dropped, so a third client cannot take over.
        (PX4 itself tests the previously stored address, which is its configured remote 127.0.0.1, so in SITL
        it latches the very first sender; the rule above is the documented intent.)
  FIRST latch the first sender from any host at once, then ignore everyone else (MAVSDK `udpin` style for the
        offboard app: reply to whoever talks to me first).
  LAST  no latch: accept everyone, reply to the latest sender (pymavlink `udpin`).
A client (`udpout`) endpoint has its partner fixed to the server address and uses a connected socket, so the
kernel filters other senders and reports ICMP errors (ECONNREFUSED when the server is gone). A bound endpoint
connects its socket to the partner once PX4 or FIRST has latched it (a latch is for the endpoint's lifetime, as in
PX4: no re-latching when the partner goes quiet), so the kernel drops a foreign flood before it fills the receive
buffer the partner's datagrams need (issue 17: 50,000 junk datagrams/s cost 60 % of the setpoints). Datagrams
from others already queued before the latch are still dropped here (`foreign_ignored`).

The receive buffer (SO_RCVBUF) holds RX_HOLD_S of the partner's datagrams at `rx_rate_hz` (see rcvbuf_request).

Errors from sending are counted in `stats.send_errors`, never raised into the caller's loops. A port already in
use raises AddressInUseError naming the address.
"""
from __future__ import annotations

import asyncio
import contextlib
import enum
import errno
import functools
import ipaddress
import itertools
import random
import re
import socket
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields

from mavlink_bridge.px4 import PARTNER_LATCH_ANY_HOST_S

DEFAULT_HOST = "127.0.0.1"
RX_QUEUE_LEN = 4096         # datagrams held for a slow reader before the oldest are dropped (`rx_overflow`)
# Receive buffer sizing. The busiest partner sends 1,000 datagrams/s (the app's highest --rate; the plant's telemetry
# is one datagram per 4 ms tick). A reader stalled longer than RX_HOLD_S has lost the link anyway (PX4's
# COM_OF_LOSS_T is 1 s by default). Linux charges each datagram its buffer's "truesize", not its length: measured
# on loopback, 833 bytes for a 60-byte datagram, 1,282 for 200, 2,326 for 1,000 (filling a 200,000-byte buffer).
RX_RATE_HZ = 1000.0
RX_HOLD_S = 1.0
RX_TRUESIZE_BYTES = 1282

Address = tuple[str, int]


# Ports handed out by free_udp_ports(): below the kernel's ephemeral range, so no socket the kernel auto-binds
# (bind to port 0, an unbound sendto, a connected client) can take one between our choosing it and its owner
# process binding it. A per-process random start keeps two test or scenario processes on different ports.
_FREE_PORTS_LOW = 20000
_EPHEMERAL_FALLBACK = 32768


@functools.cache
def _ephemeral_low() -> int:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return _EPHEMERAL_FALLBACK


_free_lock = threading.Lock()
_free_next: itertools.cycle | None = None


def free_udp_ports(n: int, host: str = DEFAULT_HOST) -> list[int]:
    """n distinct UDP ports on `host` that nobody holds right now, for processes that will bind them.

    Unlike binding port 0 and releasing it (the kernel's choice), these come from below the ephemeral range, in
    turn from one process-wide counter: a flight started in another thread, or a client socket the kernel binds
    meanwhile, cannot be given the same port before its owner binds it."""
    global _free_next
    high = min(_ephemeral_low(), 65536)
    low = _FREE_PORTS_LOW if high - _FREE_PORTS_LOW >= 1000 else 1024
    out: list[int] = []
    with _free_lock:
        if _free_next is None:
            start = random.randrange(low, high)
            _free_next = itertools.cycle(itertools.chain(range(start, high), range(low, start)))
        for _ in range(high - low):
            if len(out) == n:
                break
            port = next(_free_next)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    continue
            out.append(port)
    if len(out) < n:
        raise AddressInUseError(errno.EADDRINUSE, f"no {n} free UDP ports on {host} in {low}-{high - 1}")
    return out


class EndpointError(ValueError):
    """An endpoint string that cannot be parsed; the message quotes it."""


class AddressInUseError(OSError):
    """The local UDP address is taken (another plant or app still running?)."""


class EndpointClosed(ConnectionError):
    """recv() on an endpoint that was closed."""


class Partner(enum.Enum):
    PINNED = "pinned"
    PX4 = "px4"
    FIRST = "first"
    LAST = "last"


@dataclass(frozen=True, slots=True)
class EndpointSpec:
    """A parsed endpoint string: bind HOST:PORT (`udp`, `udpin`) or talk to HOST:PORT (`udpout`)."""

    mode: str       # "bind" | "connect"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{'udpin' if self.mode == 'bind' else 'udpout'}:{self.host}:{self.port}"


_URL = re.compile(r"^(?:(udp|udpin|udpout):(?://)?)?(?:(\[[^\]]*\]|[^:]*):)?(\d+)$")


def parse_endpoint(text: str) -> EndpointSpec:
    """'udpin:0.0.0.0:14540' -> EndpointSpec('bind', '0.0.0.0', 14540); a bare port binds on loopback."""
    m = _URL.match(text.strip())
    if m is None:
        raise EndpointError(f"endpoint {text!r}: expected udp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT or PORT")
    scheme, host, port = m.group(1) or "udp", (m.group(2) or "").strip("[]"), int(m.group(3))
    if not 0 <= port <= 65535 or (scheme == "udpout" and port == 0):
        raise EndpointError(f"endpoint {text!r}: port {port} is out of range")
    if scheme == "udpout" and not host:
        raise EndpointError(f"endpoint {text!r}: udpout needs a host")
    return EndpointSpec("connect" if scheme == "udpout" else "bind", host or DEFAULT_HOST, port)


@dataclass(slots=True)
class EndpointStats:
    datagrams_in: int = 0           # accepted and queued for recv()
    bytes_in: int = 0
    datagrams_out: int = 0
    bytes_out: int = 0
    foreign_ignored: int = 0        # from an address other than the latched partner
    unlatched_ignored: int = 0      # before a partner was latched: an address not yet eligible (PX4 rule), or
                                    # a datagram `latch_when` refused (junk)
    no_destination: int = 0         # send() with neither a partner nor a remote
    send_errors: int = 0            # OSError from the socket (ECONNREFUSED, ENETUNREACH, ...)
    rx_overflow: int = 0            # dropped because the reader fell RX_QUEUE_LEN datagrams behind
    connect_errors: int = 0         # connect() to a latched partner failed (the user-space filter still holds)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def rcvbuf_request(rate_hz: float = RX_RATE_HZ, hold_s: float = RX_HOLD_S,
                   truesize_bytes: int = RX_TRUESIZE_BYTES) -> int:
    """The SO_RCVBUF value to ask for: rate x hold x truesize, halved because Linux doubles what it is given (the
    doubled value is the limit, overhead included; socket(7)). Defaults: 1000 x 1.0 x 1282 / 2 = 641,000, i.e. a
    1.28 MB buffer. The kernel caps the request at net.core.rmem_max (Debian's default 212,992 gives 425,984:
    0.33 s at 1,000 datagrams/s, 1.3 s at the app's default 250); `UdpEndpoint.rcvbuf_bytes` says what it got."""
    return max(1, int(rate_hz * hold_s * truesize_bytes) // 2)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class UdpEndpoint(asyncio.DatagramProtocol):
    """One UDP socket, its partner and a receive queue. Make one with `await UdpEndpoint.open(...)`."""

    def __init__(self, spec: EndpointSpec, remote: Address | None, partner: Partner, queue_len: int,
                 latch_any_host_after_s: float, rx_rate_hz: float = RX_RATE_HZ,
                 latch_when: Callable[[bytes], bool] | None = None):
        self.spec = spec
        self.latch_when = latch_when
        self.remote = remote
        self.policy = partner
        self.latch_any_host_after_s = latch_any_host_after_s
        self.rx_rate_hz = rx_rate_hz
        self.stats = EndpointStats()
        self.partner: Address | None = remote if spec.mode == "connect" else None
        self._filter = spec.mode == "bind"          # a connected socket is filtered by the kernel
        self._transport: asyncio.DatagramTransport | None = None
        self._queue: deque[bytes] = deque()
        self._queue_len = queue_len
        self._waiter: asyncio.Future | None = None
        self._closed = False
        self._opened_at = 0.0
        self.connected = spec.mode == "connect"      # the socket itself filters by source address
        self._sock: socket.socket | None = None      # a bound endpoint's socket, to connect() it to its partner

    @classmethod
    async def open(cls, endpoint: str | EndpointSpec, *, remote: Address | str | None = None,
                   partner: Partner = Partner.PX4, queue_len: int = RX_QUEUE_LEN,
                   latch_any_host_after_s: float = PARTNER_LATCH_ANY_HOST_S,
                   rx_rate_hz: float = RX_RATE_HZ,
                   latch_when: Callable[[bytes], bool] | None = None) -> "UdpEndpoint":
        """Bind or connect as `endpoint` says. `remote` ("HOST:PORT" or a tuple) is where a bound endpoint sends
        before it has a partner; `latch_any_host_after_s` is PX4's 3 s for non-loopback partners; `rx_rate_hz` the
        partner's datagram rate, which sizes the receive buffer (rcvbuf_request); `latch_when(datagram)`, if given,
        must hold for the datagram that latches a partner (the app's: a whole MAVLink frame, link.starts_with_frame)."""
        spec = parse_endpoint(endpoint) if isinstance(endpoint, str) else endpoint
        if isinstance(remote, str):
            r = parse_endpoint(f"udpout:{remote}")
            remote = (r.host, r.port)
        if spec.mode == "connect":
            remote = (spec.host, spec.port)
        elif partner is Partner.PINNED and remote is None:
            raise EndpointError(f"endpoint {spec}: a pinned partner needs a remote address")
        loop = asyncio.get_running_loop()
        self = cls(spec, remote, partner, queue_len, latch_any_host_after_s, rx_rate_hz, latch_when)
        try:
            if spec.mode == "connect":
                await loop.create_datagram_endpoint(lambda: self, remote_addr=remote)
            else:       # our own socket: asyncio's wrapper of the one it makes refuses connect()
                family, *_, address = (await loop.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM))[0]
                self._sock = socket.socket(family, socket.SOCK_DGRAM)
                try:
                    self._sock.setblocking(False)
                    self._sock.bind(address)
                    await loop.create_datagram_endpoint(lambda: self, sock=self._sock)
                except BaseException:
                    self._sock.close()
                    raise
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise AddressInUseError(errno.EADDRINUSE, f"udp {spec.host}:{spec.port} is already in use "
                                                          f"(is another plant or offboard app running?)") from None
            raise OSError(exc.errno, f"udp {spec}: {exc.strerror}") from None
        self._opened_at = loop.time()
        if partner is Partner.PINNED:       # numeric, as datagrams' sources are compared with it
            info = await loop.getaddrinfo(remote[0], remote[1], type=socket.SOCK_DGRAM)
            self.partner = self.remote = (info[0][4][0], info[0][4][1])
            self._connect(self.partner)
        return self

    def describe(self) -> str:
        """'udp 127.0.0.1:14580 <-> 127.0.0.1:14540 (pinned)': our address, the partner's and the rule, for logs."""
        host, port = self.local_address
        if self.partner is not None:
            how = {Partner.PINNED: "pinned", Partner.PX4: "latched, PX4's rule", Partner.FIRST: "latched first",
                   Partner.LAST: "latest sender"}[self.policy] if self.spec.mode == "bind" else "udpout"
            peer = f"{self.partner[0]}:{self.partner[1]} ({how})"
        else:
            peer = "no partner yet" + (f", sending to {self.remote[0]}:{self.remote[1]}" if self.remote else "")
        return f"udp {host}:{port} <-> {peer}"

    # --- asyncio.DatagramProtocol ------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        with contextlib.suppress(OSError):      # the kernel's default buffer is still a working one
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_request(self.rx_rate_hz))

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        source = (addr[0], addr[1])
        if self._filter and source != self.partner and not self._accept_new_partner(source, data):
            return
        stats = self.stats
        stats.datagrams_in += 1
        stats.bytes_in += len(data)
        if len(self._queue) >= self._queue_len:
            self._queue.popleft()
            stats.rx_overflow += 1
        self._queue.append(data)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _accept_new_partner(self, source: Address, data: bytes) -> bool:
        """Apply the partner policy to a datagram `data` from `source`, which is not the current partner."""
        if self.policy is Partner.LAST:
            self.partner = source
            return True
        if self.partner is not None:      # PINNED always has one: a datagram queued before connect() is foreign
            self.stats.foreign_ignored += 1
            return False
        if self.policy is Partner.PX4 and not _is_loopback(source[0]):
            waited = asyncio.get_running_loop().time() - self._opened_at
            if waited <= self.latch_any_host_after_s:
                self.stats.unlatched_ignored += 1
                return False
        if self.latch_when is not None and not self.latch_when(data):
            self.stats.unlatched_ignored += 1
            return False
        self.partner = source
        self._connect(source)
        return True

    def _connect(self, partner: Address) -> None:
        """Let the kernel drop every other sender from now on. The latch stands if this fails (counted)."""
        try:
            self._sock.connect(partner)
        except OSError:
            self.stats.connect_errors += 1
        else:
            self.connected = True

    def error_received(self, exc: Exception) -> None:
        self.stats.send_errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        self._closed = True
        self._wake_reader()

    # --- the API -----------------------------------------------------------------------------------------------
    @property
    def local_address(self) -> Address:
        host, port = self._transport.get_extra_info("sockname")[:2]
        return host, port

    @property
    def rcvbuf_bytes(self) -> int:
        """The receive buffer the kernel granted [bytes, overhead included] (rcvbuf_request)."""
        return self._transport.get_extra_info("socket").getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    @property
    def destination(self) -> Address | None:
        """Where send() goes now: the partner, else the configured remote, else nowhere."""
        return self.partner if self.partner is not None else self.remote

    def send(self, data: bytes) -> bool:
        """Send one datagram; False (and counted) when there is nobody to send to or the endpoint is closed."""
        dest = self.destination
        if dest is None or self._closed or self._transport is None or self._transport.is_closing():
            self.stats.no_destination += 1
            return False
        if self.spec.mode == "connect":
            self._transport.sendto(data)
        else:
            self._transport.sendto(data, dest)     # an OSError comes back through error_received
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(data)
        return True

    async def recv(self) -> bytes:
        """The next accepted datagram; EndpointClosed once the endpoint is closed and drained."""
        while not self._queue:
            if self._closed:
                raise EndpointClosed(f"udp {self.spec} is closed")
            if self._waiter is not None:
                raise RuntimeError("UdpEndpoint.recv() is already being awaited by another task")
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._queue.popleft()

    def recv_nowait(self) -> bytes | None:
        """The next queued datagram, or None."""
        return self._queue.popleft() if self._queue else None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._transport is not None:
                self._transport.close()
            self._wake_reader()

    def _wake_reader(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def __aenter__(self) -> "UdpEndpoint":
        return self

    async def __aexit__(self, *exc_info) -> None:
        self.close()
