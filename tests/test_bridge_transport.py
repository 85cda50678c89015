"""UdpEndpoint on real loopback sockets: partner latching, reply-to-sender, udpout, port in use, dead peers.

Plain asyncio: each test runs its coroutine with asyncio.run. Ports are ephemeral (bind port 0) or from
free_udp_ports, so tests do not collide with each other or with a running plant. Waits are bounded by asyncio.timeout, never sleeps.
"""
import asyncio
import socket

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.transport import (AddressInUseError, EndpointClosed, EndpointError, EndpointSpec, Partner,
                                      UdpEndpoint, parse_endpoint, rcvbuf_request)

WAIT_S = 5.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


async def recv(ep):
    async with asyncio.timeout(WAIT_S):
        return await ep.recv()


def client_socket():
    """A plain blocking UDP socket on an ephemeral loopback port, as a third-party peer."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(WAIT_S)
    return s


@pytest.mark.parametrize("text, spec", [
    ("14540", EndpointSpec("bind", "127.0.0.1", 14540)),
    ("udp:14540", EndpointSpec("bind", "127.0.0.1", 14540)),
    ("udp::14540", EndpointSpec("bind", "127.0.0.1", 14540)),
    ("udp:0.0.0.0:14550", EndpointSpec("bind", "0.0.0.0", 14550)),
    ("udpin:127.0.0.1:14540", EndpointSpec("bind", "127.0.0.1", 14540)),
    ("udpin://0.0.0.0:14540", EndpointSpec("bind", "0.0.0.0", 14540)),
    ("udpout:localhost:14580", EndpointSpec("connect", "localhost", 14580)),
    ("udpout://127.0.0.1:14580", EndpointSpec("connect", "127.0.0.1", 14580)),
    ("udp:[::1]:14540", EndpointSpec("bind", "::1", 14540)),
])
def test_parse_endpoint(text, spec):
    assert parse_endpoint(text) == spec


@pytest.mark.parametrize("text", ["tcp:127.0.0.1:5760", "udp:host", "udpout:14580", "udp:1.2.3.4:70000", ""])
def test_parse_endpoint_errors_quote_the_text(text):
    with pytest.raises(EndpointError, match="endpoint"):
        parse_endpoint(text)


def test_px4_partner_latching_keeps_the_first_loopback_sender_and_the_kernel_drops_a_foreign_flood():
    """Issue 17: 50,000 junk datagrams/s from another local port filled the socket buffer the partner needs. Once
    the partner is latched the socket is connected to it, so the kernel drops the junk before it is queued."""
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0") as ep:
            port = ep.local_address[1]
            first, third = client_socket(), client_socket()
            first.sendto(b"hello from the first", ("127.0.0.1", port))
            assert await recv(ep) == b"hello from the first"
            assert ep.partner == first.getsockname() and ep.connected
            third.sendto(b"take over", ("127.0.0.1", port))
            for _ in range(20_000):                          # more than the buffer holds (about 1,500 of these)
                third.sendto(b"\xfd" * 60, ("127.0.0.1", port))
            for k in range(100):
                first.sendto(b"sp%d" % k, ("127.0.0.1", port))
            got = [await recv(ep) for _ in range(100)]
            assert got == [b"sp%d" % k for k in range(100)]  # every partner datagram, in order, nothing between
            assert ep.stats.datagrams_in == 101 and ep.stats.foreign_ignored == 0   # dropped by the kernel
            assert ep.send(b"reply")
            assert first.recvfrom(100) == (b"reply", ("127.0.0.1", port))
            return first, third
    for s in run(main()):
        s.close()


def test_the_receive_buffer_is_sized_for_the_partner_rate():
    assert rcvbuf_request(1000.0, 1.0, 1282) == 641_000
    with open("/proc/sys/net/core/rmem_max") as f:
        rmem_max = int(f.read())

    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0") as ep:
            # Linux doubles the request, capped at rmem_max (socket(7))
            assert ep.rcvbuf_bytes == 2 * min(rcvbuf_request(), rmem_max)
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", rx_rate_hz=250.0) as ep:
            assert ep.rcvbuf_bytes == 2 * min(rcvbuf_request(250.0), rmem_max)
    run(main())


def test_px4_rule_latches_another_host_only_after_3_s():
    """Non-loopback sources cannot be produced on loopback, so the protocol callback is driven directly."""
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0") as ep:           # PX4's 3 s
            ep.datagram_received(b"early", ("192.0.2.7", 14550))        # TEST-NET-1, never sent on the wire
            assert ep.partner is None and ep.stats.unlatched_ignored == 1 and ep.recv_nowait() is None
            ep.datagram_received(b"local", ("127.0.0.1", 14550))       # loopback latches at once
            assert ep.partner == ("127.0.0.1", 14550)
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", latch_any_host_after_s=0.0) as ep:
            ep.datagram_received(b"late", ("192.0.2.7", 14550))         # as if 3 s had passed
            assert ep.partner == ("192.0.2.7", 14550)
            assert ep.recv_nowait() == b"late"
    run(main())


def test_first_policy_latches_any_host_at_once():
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", partner=Partner.FIRST) as ep:
            ep.datagram_received(b"x", ("192.0.2.7", 14550))
            ep.datagram_received(b"y", ("192.0.2.8", 14550))
            assert ep.partner == ("192.0.2.7", 14550) and ep.stats.foreign_ignored == 1
    run(main())


def test_a_pinned_endpoint_hears_its_peer_only_from_the_first_datagram_on():
    """Issue 28: PINNED connects the socket to the configured remote when it opens; a process that speaks first
    from another port gets nothing in and nothing back (real sockets on loopback)."""
    async def main():
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind(("127.0.0.1", 0))
        peer.settimeout(1.0)
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        stranger.settimeout(0.2)
        try:
            async with await UdpEndpoint.open("udpin:127.0.0.1:0", remote=("localhost", peer.getsockname()[1]),
                                              partner=Partner.PINNED) as ep:
                assert ep.partner == peer.getsockname() and ep.connected
                assert ep.describe() == (f"udp 127.0.0.1:{ep.local_address[1]} <-> "
                                         f"127.0.0.1:{peer.getsockname()[1]} (pinned)")
                stranger.sendto(b"first!", ep.local_address)
                peer.sendto(b"peer", ep.local_address)
                assert await asyncio.wait_for(ep.recv(), 2.0) == b"peer" and ep.recv_nowait() is None
                assert ep.send(b"reply") and peer.recv(100) == b"reply"
                with pytest.raises((TimeoutError, socket.timeout)):
                    stranger.recv(100)
        finally:
            peer.close()
            stranger.close()
        with pytest.raises(EndpointError, match="pinned partner needs a remote"):
            await UdpEndpoint.open("udpin:127.0.0.1:0", partner=Partner.PINNED)
    run(main())


@pytest.mark.parametrize("signed", [False, True])
def test_an_app_endpoint_latches_only_a_whole_mavlink_frame_not_junk_sent_first(signed):
    """The app's end (FIRST, latch_on_frame): a local process that sends junk, a corrupted frame or (with signing)
    an unsigned heartbeat before the vehicle speaks does not take the link; the vehicle's first frame latches it."""
    key = bytes(range(32))
    from mavlink_bridge.link import Link
    from mavlink_bridge.signing import Signer
    vehicle = Link(1, 1, signer=Signer(key) if signed else None)
    forger = Link(1, 1)                                               # no key
    good = vehicle.encode(mm.heartbeat())
    corrupted = bytearray(forger.encode(mm.heartbeat()))
    corrupted[-1] ^= 0xFF                                             # CRC no longer checks

    async def main():
        conn = await MavConnection.open("udpin:127.0.0.1:0", sysid=255, compid=190, partner=Partner.FIRST,
                                        signer=Signer(key) if signed else None, latch_on_frame=True)
        async with conn:
            attacker, plant = client_socket(), client_socket()
            addr = conn.endpoint.local_address
            refused = [b"\xfd junk" * 20, bytes(corrupted)] + ([forger.encode(mm.heartbeat())] if signed else [])
            for data in refused:
                attacker.sendto(data, addr)
            plant.sendto(good, addr)
            msgs = await asyncio.wait_for(conn.recv(), WAIT_S)
            assert [type(m).__name__ for m in msgs] == ["MAVLink_heartbeat_message"]
            assert conn.endpoint.partner == plant.getsockname()
            assert conn.endpoint.stats.unlatched_ignored == len(refused)
            attacker.close()
            plant.close()
    run(main())


def test_last_policy_replies_to_the_latest_sender():
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", partner=Partner.LAST) as ep:
            port = ep.local_address[1]
            a, b = client_socket(), client_socket()
            a.sendto(b"a", ("127.0.0.1", port))
            await recv(ep)
            b.sendto(b"b", ("127.0.0.1", port))
            await recv(ep)
            ep.send(b"to b")
            assert b.recvfrom(100)[0] == b"to b"
            a.close(), b.close()
    run(main())


def test_bound_endpoint_talks_first_to_its_remote_then_replies_to_the_partner():
    """PX4's pattern: send to 127.0.0.1:14540 from the bound port at once, then answer whoever latched."""
    async def main():
        listener = client_socket()
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", remote=listener.getsockname()) as ep:
            assert ep.send(b"heartbeat")
            data, source = listener.recvfrom(100)
            assert data == b"heartbeat" and source == ep.local_address
            other = client_socket()                                 # the app answers from another port
            other.sendto(b"answer", source)
            assert await recv(ep) == b"answer"
            ep.send(b"reply")
            assert other.recvfrom(100)[0] == b"reply"
            other.close()
        listener.close()
    run(main())


def test_udpout_client_and_reply_to_sender_server():
    async def main():
        async with await MavConnection.open("udpin:127.0.0.1:0", sysid=245, compid=190,
                                            partner=Partner.FIRST) as server:
            port = server.endpoint.local_address[1]
            async with await MavConnection.open(f"udpout:127.0.0.1:{port}", sysid=1, compid=1) as client:
                assert client.send(mm.heartbeat())
                (hb,) = await asyncio.wait_for(server.recv(), WAIT_S)
                assert hb.get_srcSystem() == 1
                assert server.endpoint.partner == client.endpoint.local_address
                server.send(mm.statustext("pong"))
                (pong,) = await asyncio.wait_for(client.recv(), WAIT_S)
                assert pong.text == "pong"
    run(main())


def test_port_in_use_is_a_clear_error():
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0") as ep:
            port = ep.local_address[1]
            with pytest.raises(AddressInUseError, match=f"udp 127.0.0.1:{port} is already in use"):
                await UdpEndpoint.open(f"udpin:127.0.0.1:{port}")
    run(main())


def test_sending_to_a_dead_peer_never_raises():
    async def main():
        dead = client_socket()
        dead_port = dead.getsockname()[1]
        dead.close()                                                # nobody listens there any more
        async with await UdpEndpoint.open(f"udpout:127.0.0.1:{dead_port}") as client:
            refused = asyncio.Event()
            count = client.error_received
            client.error_received = lambda exc: (count(exc), refused.set())
            assert client.send(b"anyone?")
            await asyncio.wait_for(refused.wait(), WAIT_S)          # ECONNREFUSED comes back as an ICMP error
            assert client.stats.send_errors == 1
            assert client.send(b"still nobody?")                     # and the endpoint keeps working
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", remote=("127.0.0.1", dead_port)) as bound:
            for _ in range(10):
                assert bound.send(b"anyone?")
        assert not client.send(b"closed")                          # closed: refused, counted, no exception
        assert client.stats.no_destination == 1
    run(main())


def test_send_without_destination_is_counted():
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0") as ep:
            assert ep.destination is None
            assert not ep.send(b"nobody")
            assert ep.stats.no_destination == 1
    run(main())


def test_close_wakes_a_waiting_reader():
    async def main():
        ep = await UdpEndpoint.open("udpin:127.0.0.1:0")
        reader = asyncio.create_task(ep.recv())
        await asyncio.sleep(0)                                      # let the reader start waiting
        ep.close()
        with pytest.raises(EndpointClosed):
            await asyncio.wait_for(reader, WAIT_S)
    run(main())


def test_a_slow_reader_loses_the_oldest_datagrams_counted():
    async def main():
        async with await UdpEndpoint.open("udpin:127.0.0.1:0", partner=Partner.LAST, queue_len=2) as ep:
            for k in range(5):
                ep.datagram_received(bytes([k]), ("127.0.0.1", 9))
            assert ep.stats.rx_overflow == 3
            assert [ep.recv_nowait(), ep.recv_nowait(), ep.recv_nowait()] == [b"\x03", b"\x04", None]
    run(main())


def test_free_udp_ports_are_distinct_bindable_and_outside_the_kernels_ephemeral_range():
    """The allocator the harnesses, scenarios and demo share: threads asking at once get disjoint ports, none of
    which the kernel could hand to an auto-bound socket meanwhile, and a port someone holds is skipped."""
    from concurrent.futures import ThreadPoolExecutor

    from mavlink_bridge.transport import _ephemeral_low, free_udp_ports
    with ThreadPoolExecutor(max_workers=4) as pool:
        batches = list(pool.map(lambda _: free_udp_ports(4), range(40)))
    ports = [p for batch in batches for p in batch]
    assert len(set(ports)) == len(ports) == 160
    assert all(1024 <= p < _ephemeral_low() for p in ports)
    # The allocator counts up from where it is: hold the next two ports in turn, and it steps over them
    (last,) = free_udp_ports(1)
    while last + 3 >= _ephemeral_low():     # at the top of the range: let the counter wrap to the bottom
        (last,) = free_udp_ports(1)
    held = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for k, s in enumerate(held, start=1):
            s.bind(("127.0.0.1", last + k))
        assert free_udp_ports(1) == [last + 3]
    finally:
        for s in held:
            s.close()
