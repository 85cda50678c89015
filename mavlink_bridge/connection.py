"""A Link over a UdpEndpoint: what the plant server and the offboard app hold. Still thin: no tasks inside."""
from __future__ import annotations

import functools
from collections.abc import Iterable

from mavlink_bridge.codec import MAVLinkMessage
from mavlink_bridge.link import Link, LinkEvent, starts_with_frame
from mavlink_bridge.signing import Signer
from mavlink_bridge.transport import Address, EndpointSpec, Partner, UdpEndpoint


class MavConnection:
    """`send(msg)` encodes and sends one datagram; `await recv()` gives the messages and events of the next one."""

    def __init__(self, link: Link, endpoint: UdpEndpoint):
        self.link = link
        self.endpoint = endpoint

    @classmethod
    async def open(cls, endpoint: str | EndpointSpec, *, sysid: int, compid: int, remote: Address | str | None = None,
                   partner: Partner = Partner.PX4, signer: Signer | None = None,
                   latch_on_frame: bool = False) -> "MavConnection":
        """`latch_on_frame`: latch a partner only on a datagram that opens with a whole MAVLink frame (signed with
        `signer`'s key when there is one), so junk sent before the peer speaks cannot take the link."""
        link = Link(sysid, compid, signer=signer)
        latch_when = None
        if latch_on_frame:
            latch_when = functools.partial(starts_with_frame, key=None if signer is None else signer.key)
        return cls(link, await UdpEndpoint.open(endpoint, remote=remote, partner=partner, latch_when=latch_when))

    def send(self, msg: MAVLinkMessage) -> bool:
        """Encode and send `msg` alone in a datagram; False when there is nobody to send to (see UdpEndpoint)."""
        return self.endpoint.send(self.link.encode(msg))

    def send_many(self, msgs: Iterable[MAVLinkMessage]) -> bool:
        """Several messages in one datagram (fewer syscalls and wake-ups per lockstep tick)."""
        return self.endpoint.send(b"".join(map(self.link.encode, msgs)))

    async def recv(self) -> list[MAVLinkMessage | LinkEvent]:
        """Messages and link events of the next datagram (possibly an empty list for garbage)."""
        return self.link.receive_datagram(await self.endpoint.recv())

    def recv_nowait(self) -> list[MAVLinkMessage | LinkEvent] | None:
        """Like recv() for an already queued datagram; None when nothing is queued."""
        data = self.endpoint.recv_nowait()
        return None if data is None else self.link.receive_datagram(data)

    def close(self) -> None:
        self.endpoint.close()

    async def __aenter__(self) -> "MavConnection":
        return self

    async def __aexit__(self, *exc_info) -> None:
        self.close()
