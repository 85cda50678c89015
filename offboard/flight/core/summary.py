"""The end-of-flight summary of a MAVLink flight: tracking errors over the trajectory phase, timing, link loss.

The tracking metrics are those of the in-process closed loop, computed by the same code
(`offboard.controllers.metrics.TrackingMetrics`, one numba call per step, no time series kept), with the plant state
replaced by what the app knew: the telemetry estimate (p, v, q, Omega); the rotor speeds are unknown to the app and
left at zero (the summary reports no effort). The app's window is the trajectory phase only: [take-off end,
take-off end + track] in controller time; the scenarios measure their criteria windows with the same `TrackLog`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from offboard.controllers.base import Command, Estimate, Reference
from offboard.controllers.metrics import DIVERGENCE_M, TrackingMetrics


class TrackLog:
    """Streaming tracking metrics of one vehicle from its telemetry estimate, over `windows` [s] of the caller's
    time. Divergence (simulate's rule) is detected, with its time, but does not stop the metrics: the estimate of a
    vehicle that tipped over is still what it reports."""

    def __init__(self, windows: Sequence[tuple[float, float]], control_dt: float) -> None:
        self.windows = [tuple(map(float, w)) for w in windows]
        self.k = 0
        self.last_t = 0.0
        self._metrics = TrackingMetrics(1, self.windows, control_dt, stop_at_divergence=False)
        self._x = np.zeros((1, 17))

    def record(self, t: float, est: Estimate, ref: Reference, cmd: Command) -> None:
        """One control step at time t [s]."""
        x = self._x[0]
        x[0:3], x[3:6], x[6:10], x[10:13] = est.p_enu[0], est.v_enu[0], est.q_enu_flu[0], est.omega_flu[0]
        self._metrics.observe(t, self._x, ref, cmd)
        self.k += 1
        self.last_t = t

    @property
    def diverged_at_s(self) -> float | None:
        """Time of the first step with a position error beyond DIVERGENCE_M or a tilt beyond 90 deg, or None."""
        return float(self._metrics.t_diverged[0]) if self._metrics.diverged[0] else None

    def metrics(self, window: int = 0) -> dict[str, float]:
        """TrackingMetrics.window names (pos_rms_m, pos_max_m, vel_rms_m/s, att_rms_deg, ...) -> value over window
        number `window`, NaN if it was never reached; plus saturated_s over every recorded step."""
        out = {name: float(v[0]) for name, v in self._metrics.window(window).items()}
        out["saturated_s"] = float(self._metrics.totals()["saturated_s"][0])
        return out


@dataclass
class FlightSummary:
    """What the app prints at the end of every flight, whatever ended it."""

    controlled_s: float = 0.0             # time under the controller (take-off + trajectory) [s, vehicle time]
    takeoff_s: float = 0.0                # of which take-off
    tracked_s: float = 0.0                # of which the trajectory phase actually flown
    landing_s: float = math.nan           # from the Land command to landed / disarmed [s, vehicle time]
    tracking: dict[str, float] = field(default_factory=dict)   # TrackLog.metrics() names -> value, trajectory window
    diverged_at_s: float | None = None    # controller time of the first divergence (simulate's rule), if any
    heartbeat_gaps: int = 0               # HEARTBEAT gaps > 1.5 s while other messages kept arriving
    heartbeats_ignored: int = 0           # HEARTBEATs of the vehicle's system from another component (HeartbeatGate)
    heartbeats_unconfirmed: int = 0       # mode changes one HEARTBEAT said and the next did not (HeartbeatGate)
    control_steps: int = 0
    deadline_misses: int = 0              # fixed-rate slots with no setpoint (0 in lockstep)
    stale_steps: int = 0                  # steps that held the last command for stale telemetry
    long_gaps: int = 0                    # updates after a gap > CONTROL_DT_MAX_S, integrated as one period
    messages_received: int = 0
    messages_sent: int = 0
    messages_lost: int = 0                # sequence gaps (Link stats)
    link_errors: int = 0                  # dropped frames: CRC, junk, signing refusals ... (Link stats)
    datagrams_received: int = 0           # every datagram that reached the app's MAVLink parser (Link stats)
    refused: dict[str, int] = field(default_factory=dict)   # telemetry samples refused, by reason (estimator)
    touchdown_m_s: float = math.nan      # descent speed at the landing's touchdown (offboard.flight.core.outcome) [m/s]
    outcome: str = ""                     # the outcome judge's line when the flight was not complete
    texts_repeated: int = 0               # vehicle STATUSTEXTs not shown: the same text within a second
    wall_s: float = 0.0                   # wall time from connection to the end [s]

    @property
    def loss_pct(self) -> float:
        total = self.messages_received + self.messages_lost
        return 100.0 * self.messages_lost / total if total else 0.0

    def lines(self) -> list[str]:
        m = self.tracking
        landing = "" if math.isnan(self.landing_s) else f", landing {self.landing_s:.1f} s"
        out = [f"flown: {self.controlled_s:.1f} s under control ({self.takeoff_s:.1f} s take-off, "
               f"{self.tracked_s:.1f} s trajectory){landing}; {self.wall_s:.2f} s wall"]
        if m and math.isfinite(m.get("pos_rms_m", math.nan)):
            out.append(f"tracking (trajectory phase): position RMS {m['pos_rms_m']:.4f} m, max {m['pos_max_m']:.4f} m; "
                       f"velocity RMS {m['vel_rms_m/s']:.4f} m/s; attitude RMS {m['att_rms_deg']:.2f} deg; "
                       f"nominal mixer saturated {m['saturated_s']:.2f} s of the flight")
        else:
            out.append("tracking (trajectory phase): not reached")
        if self.outcome:
            out.append(f"outcome: {self.outcome}")
        elif math.isfinite(self.touchdown_m_s):
            out.append(f"touchdown: {self.touchdown_m_s:.2f} m/s descent")
        if self.diverged_at_s is not None:
            out.append(f"diverged at t = {self.diverged_at_s:.2f} s under control (position error > "
                       f"{DIVERGENCE_M:g} m or tilt > 90 deg)")
        out.append(f"timing: {self.control_steps} control steps, {self.deadline_misses} deadline misses, "
                   f"{self.stale_steps} held on stale telemetry"
                   + (f", {self.long_gaps} gaps > 20 ms integrated as one step" if self.long_gaps else ""))
        refused = sum(self.refused.values())
        detail = ", ".join(f"{n} {why}" for why, n in self.refused.items() if n)
        out.append(f"input: {self.datagrams_received} datagrams; {refused} telemetry samples refused"
                   f"{f' ({detail})' if detail else ''}; {self.texts_repeated} repeated vehicle messages not shown")
        out.append(f"link: {self.messages_received} received, {self.messages_sent} sent, {self.messages_lost} lost "
                   f"({self.loss_pct:.2f} %), {self.link_errors} dropped as invalid, {self.heartbeat_gaps} heartbeat "
                   f"gaps"
                   + (f"; {self.heartbeats_ignored} HEARTBEATs from another component ignored"
                      if self.heartbeats_ignored else "")
                   + (f"; {self.heartbeats_unconfirmed} unconfirmed mode changes ignored"
                      if self.heartbeats_unconfirmed else ""))
        return out


def finish_summary(s: FlightSummary, *, plan, track: TrackLog | None, loop, link, refused: dict[str, int],
                   heartbeat_gaps: int, wall_s: float, heartbeats=None) -> FlightSummary:
    """Fill `s` at the end of a flight: the phases flown and the tracking metrics from `track` (the plan's
    windows), the control loop's counts (`offboard.flight.core.control_step.LoopStats`), the link's
    (`mavlink_bridge.link.LinkStats`), the estimator's refusals by reason, the heartbeat gate's counts
    (`offboard.flight.core.supervisor.HeartbeatGate`, when given)."""
    if plan is not None and track is not None and track.k:
        s.controlled_s = track.last_t
        s.takeoff_s = min(plan.takeoff_s, s.controlled_s)
        s.tracked_s = max(0.0, min(s.controlled_s - plan.takeoff_s, plan.track_s))
        s.tracking = track.metrics()
        s.diverged_at_s = track.diverged_at_s
    s.control_steps = loop.steps
    s.deadline_misses, s.stale_steps, s.long_gaps = loop.deadline_misses, loop.stale_steps, loop.long_gaps
    s.messages_received, s.messages_sent, s.messages_lost = link.messages_received, link.messages_sent, link.lost
    s.link_errors, s.datagrams_received, s.wall_s = link.errors, link.datagrams_in, wall_s
    s.refused, s.heartbeat_gaps = refused, heartbeat_gaps
    if heartbeats is not None:
        s.heartbeats_ignored, s.heartbeats_unconfirmed = heartbeats.impostors, heartbeats.unconfirmed
    return s
