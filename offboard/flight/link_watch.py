"""The link supervisor wired to a flight: what the app observed goes in, and each finding becomes what the flight
does. The rules themselves are pure and live in `offboard.flight.core.supervisor`; this is the part with a clock and a loop.

- The app stamps `LinkTimes` as datagrams come in and setpoints go out, and hands every HEARTBEAT from the vehicle's
  system here (`admit`, then `on_heartbeat` and `check_take_over`).
- `run` checks the supervisor's timing rules every SUPERVISOR_PERIOD_S on a fresh `LinkObservation`.
- `act`: a lost vehicle ends the flight (Cause.LOST), a take-over too (Cause.REFUSED, `taken_over` set); every other
  finding is a line, a warning except "telemetry back".
"""
from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from offboard.flight.core.flight_types import Cause
from offboard.flight.core.intake import TelemetryIntake
from offboard.flight.core.sequencer import Phase, VehicleStatus
from offboard.flight.core.supervisor import (SUPERVISOR_PERIOD_S, Finding, HeartbeatGate, LinkObservation,
                                             LinkSupervisor, Verdict)

CONTROLLING = (Phase.TAKEOFF, Phase.TRACK)   # the phases in which a take-over is looked for


@dataclass
class LinkTimes:
    """When the app last heard from the vehicle and last spoke to it."""

    last_rx_s: float = -math.inf     # the last datagram came in [s, monotonic]
    last_tx_s: float = -math.inf     # the last setpoint went out [s, monotonic]
    heartbeat_usec: int = -1         # telemetry time when the last HEARTBEAT came [us] (lockstep), -1 before


@dataclass(eq=False)
class LinkWatch:
    """`supervisor`'s rules applied to one flight (module docstring)."""

    supervisor: LinkSupervisor
    times: LinkTimes                             # the app writes them, the watch reads them
    status: VehicleStatus
    intake: TelemetryIntake                      # and through it the estimator
    abort: Callable[[Cause, str], None]          # ends the flight (the first cause wins)
    event: Callable[..., None]                   # says a line: event(text, level="INFO")
    clock: Callable[[], float] = time.monotonic  # the monotonic clock of the times [s]
    heartbeats: HeartbeatGate = field(default_factory=HeartbeatGate, init=False)
    taken_over: bool = field(default=False, init=False)   # its failsafe or another client took the vehicle

    def observation(self) -> LinkObservation:
        est, times = self.intake.estimator, self.times
        return LinkObservation(armed=self.status.armed, last_rx_s=times.last_rx_s, last_tx_s=times.last_tx_s,
                               heartbeat_rx_s=self.status.last_heartbeat_s, heartbeat_usec=times.heartbeat_usec,
                               odometry_usec=est.odometry_time_usec, odometry_rx_s=est.odometry_rx_s,
                               imu_rx_s=est.imu_rx_s, last_refusal=est.last_refusal,
                               refusing=self.intake.refused_kinds())

    async def run(self) -> None:
        while True:
            await asyncio.sleep(SUPERVISOR_PERIOD_S)
            for finding in self.supervisor.check(self.clock(), self.observation()):
                self.act(finding)

    def act(self, finding: Finding | None) -> None:
        """The vehicle lost or taken over ends the flight, the rest is a line."""
        if finding is None:
            return
        if finding.verdict is Verdict.LOST:
            self.abort(Cause.LOST, finding.text)
        elif finding.verdict is Verdict.TAKEN_OVER:
            self.taken_over = True
            self.abort(Cause.REFUSED, finding.text)
        elif finding.verdict is Verdict.STARVED:      # the shutdown lands it (AUTO.LAND), as after the guard
            self.abort(Cause.DIVERGED, finding.text)
        else:
            self.event(finding.text, "INFO" if finding.verdict is Verdict.FRESH else "WARN")

    # --- heartbeats ----------------------------------------------------------------------------------------------
    def admit(self, target: tuple[int, int], msg) -> bool:
        """Whether a HEARTBEAT is the vehicle autopilot's (HeartbeatGate: another component of its system is not)."""
        admitted = self.heartbeats.admit(target, msg.get_srcSystem(), msg.get_srcComponent(), self.clock())
        self.act(self.heartbeats.notice)
        return admitted

    def on_heartbeat(self, msg, now: float, odometry_usec: int) -> None:
        """The vehicle's HEARTBEAT at `now` [s], when the telemetry time was `odometry_usec`: its status (the mode
        once confirmed) and the lines of what changed."""
        for change in self.status.on_heartbeat(msg, now, self.heartbeats.mode):
            self.event(change)
        self.act(self.heartbeats.notice)
        self.times.heartbeat_usec = odometry_usec

    def check_take_over(self, t: float, phase: Phase) -> None:
        """The take-over rule after a HEARTBEAT, at flight time t [s] in `phase`."""
        st = self.status
        self.act(self.supervisor.on_heartbeat(t, phase in CONTROLLING, st.heartbeat_armed, st.mode, st.custom_mode,
                                              phase.value))
