"""The link and loop figures the logging hook records with each control step (`FlightHook.on_tick`'s
`link_stats`), read when a step is logged."""
from __future__ import annotations

import math

from mavlink_bridge.link import LinkStats
from offboard.flight.core.control_step import LoopStats


def link_stats(link: LinkStats, loop: LoopStats) -> dict[str, float]:
    """Messages in and out, lost, signature failures, the last lockstep round trip [s] and step compute time [s],
    the deadline misses so far."""
    return {"messages_received": link.messages_received, "messages_sent": link.messages_sent, "lost": link.lost,
            "signature_failures": link.signing_refusals,
            "latency_s": loop.rtt_s[-1] if loop.rtt_s else math.nan,
            "loop_compute_s": loop.compute_s[-1] if loop.compute_s else math.nan,
            "deadline_misses": loop.deadline_misses}
