"""The telemetry intake of the offboard app, without I/O: ODOMETRY and HIGHRES_IMU into the estimator, and the one
place that decides when a sample is complete (the step it belongs to may run).

A sample is complete when its ODOMETRY has been accepted and a HIGHRES_IMU of the same or a later time stamp has
too, or when a newer ODOMETRY supersedes one still waiting for its IMU; never before both kinds have arrived
once. Refused samples (a sensor fault: non-finite, frozen, out of range) are said once when they start and once
when valid ones come back; they never reach the controller and do not count as telemetry, so a long run of them
is a telemetry loss (`offboard.flight.core.supervisor`). The estimator falling back on ODOMETRY alone is said on each change.
"""
from __future__ import annotations

import enum
from collections.abc import Callable

from offboard.flight.core.estimator import Estimator


class Sample(enum.Enum):
    """What one telemetry message did to the sample in the making."""

    REFUSED = "refused"        # the message was not taken (stale, repeated or a sensor fault)
    WAITING = "waiting"        # taken; the sample still waits for its other half
    COMPLETE = "complete"      # taken, and a complete sample is ready for its step


class TelemetryIntake:
    """ODOMETRY + HIGHRES_IMU -> `estimator`, with the completeness rule; `event(text, level)` gets the lines."""

    def __init__(self, estimator: Estimator, event: Callable[[str, str], None]) -> None:
        self.estimator = estimator
        self.event = event
        self.refusing: dict[str, bool] = {}   # message kind -> samples of it are being refused (said once)
        self._imu_fallback = False            # the estimator flies on ODOMETRY alone (said on each change)
        self._pending_usec = -1               # ODOMETRY time waiting for its HIGHRES_IMU

    def on_odometry(self, msg, now: float) -> Sample:
        est = self.estimator
        faults = est.stats.faults
        if not est.on_odometry(msg, now):
            self._refusal("ODOMETRY", est.stats.faults > faults)
            return Sample.REFUSED
        self._refusal("ODOMETRY", False)
        if est.imu_fallback is not self._imu_fallback:
            self._imu_fallback = est.imu_fallback
            self.event("no usable HIGHRES_IMU: angular acceleration and acceleration from ODOMETRY"
                       if est.imu_fallback else "HIGHRES_IMU in use again", "WARN" if est.imu_fallback else "INFO")
        if self._pending_usec >= 0 or est.imu_time_usec >= msg.time_usec:
            return self._complete()                 # complete, or a newer sample supersedes the waiting one
        self._pending_usec = msg.time_usec          # wait for its HIGHRES_IMU
        return Sample.WAITING

    def on_imu(self, msg, now: float) -> Sample:
        est = self.estimator
        faults = est.stats.faults
        accepted = est.on_highres_imu(msg, now)
        self._refusal("HIGHRES_IMU", not accepted and est.stats.faults > faults)
        if not accepted:
            return Sample.REFUSED
        if 0 <= self._pending_usec <= msg.time_usec:
            return self._complete()
        return Sample.WAITING

    def refused_kinds(self) -> frozenset[str]:
        """The message kinds whose samples are being refused now (for the supervisor)."""
        return frozenset(kind for kind, on in self.refusing.items() if on)

    def _complete(self) -> Sample:
        self._pending_usec = -1
        est = self.estimator
        if est.odometry_time_usec < 0 or est.imu_time_usec < 0:
            return Sample.WAITING                   # both kinds at least once before the first step
        return Sample.COMPLETE

    def _refusal(self, kind: str, refused: bool) -> None:
        if refused and not self.refusing.get(kind):
            self.refusing[kind] = True
            then = "flying on ODOMETRY" if kind == "HIGHRES_IMU" else "flying on the last valid sample"
            self.event(f"telemetry refused: {self.estimator.last_refusal}; {then}", "WARN")
        elif not refused and self.refusing.get(kind):
            self.refusing[kind] = False
            self.event(f"{kind} valid again ({self.estimator.stats.faults} samples refused so far)", "INFO")
