"""What the plant server keeps per MAVLink link, and its statistics: the link's state (codec, endpoint, stream
scheduler, impairments, refusal bookkeeping), the counters the --stats file reports, and the endpoint that hands
every accepted datagram to the server straight from the protocol callback.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mavlink_bridge.link import Link
from mavlink_bridge.transport import UdpEndpoint
from sitl_plant import telemetry
from sitl_plant.impairments import Impairer


@dataclass
class ServerStats:
    setpoints_accepted: int = 0
    setpoints_refused: int = 0        # invalid values (STATUSTEXT sent, rate-limited)
    wrong_target: int = 0             # commands / setpoints / param requests for another system or component
    own_ids_ignored: int = 0          # from sysid/compid 1/1 ("ignoring CMD with same SYS/COMP")
    commands: int = 0
    commands_unsupported: int = 0
    late_setpoints: int = 0           # lockstep: echo older than the last ODOMETRY sent
    lockstep_steps: int = 0
    realtime_fallbacks: int = 0       # lockstep -> real time after the timeout
    realtime_overruns: int = 0        # real-time ticks dropped after a lag over MAX_REALTIME_LAG_S
    handler_errors: int = 0           # decoded messages whose values could not be used (counted, dropped)
    unclaimed_refused: int = 0        # flight-critical input on a link its configured peer has not claimed
    read_only_refused: int = 0        # flight-critical input on a read-only ground-station link (gcs_read_only)
    stale_setpoints: int = 0          # signed lockstep: a setpoint echoing telemetry older than the window (refused)


@dataclass
class LinkState:
    name: str                         # "offboard" | "gcs"
    link: Link
    endpoint: UdpEndpoint
    streams: telemetry.StreamScheduler
    impair_in: Impairer | None = None
    impair_out: Impairer | None = None
    refusal_text_t: dict[str, float] = field(default_factory=dict)
    open_input: bool = True           # flight-critical input from whoever latched it (the offboard link)
    read_only: bool = False           # no flight-critical input from anyone (gcs_read_only)
    announced: tuple | None = None    # the partner last said on stderr (`_watch_partner`)
    param_list_next: int | None = None   # index of the next PARAM_VALUE of a list under way, None: none


class DispatchingEndpoint(UdpEndpoint):
    """The bridge's endpoint (partner latching, statistics, queue) handing every accepted datagram to the server
    straight from the protocol callback: in lockstep that saves a future, a task switch and an event-loop
    iteration per setpoint, a quarter of the plant's share of a round trip (bench/bench_lockstep.py)."""

    on_datagram = None                 # the server's handler, set after open()
    peer_reclaims = False              # the configured remote takes the link back from a stranger (GCS link)

    def _accept_new_partner(self, source: tuple, data: bytes) -> bool:
        if self.peer_reclaims and source == self.remote:     # docs/security.md, "Plant links"
            self.partner = source
            self._connect(source)
            return True
        return super()._accept_new_partner(source, data)

    def _connect(self, partner: tuple) -> None:
        # A stranger's latch leaves the socket unconnected: the configured peer must still get through to reclaim.
        if not self.peer_reclaims or partner == self.remote:
            super()._connect(partner)

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        super().datagram_received(data, addr)
        handler = self.on_datagram
        if handler is not None:
            while (queued := self.recv_nowait()) is not None:
                handler(queued)
