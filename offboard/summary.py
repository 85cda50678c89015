"""The end-of-flight summary of a MAVLink flight: tracking errors over the trajectory phase, timing, link loss.

The tracking metrics are those of the in-process closed loop, computed by the same streaming accumulator
(`offboard.simulate`'s recorder, one numba call per step, no time series kept), with the plant state replaced by
what the app knew: the telemetry estimate (p, v, q, Omega); the rotor speeds are unknown to the app and left at
zero (the summary reports no effort). The window is the trajectory phase only: [take-off end, take-off end +
track] in controller time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from offboard.controllers.base import Command, Estimate, Reference
from offboard.simulate import _Recorder as MetricsRecorder


class TrackLog:
    """Streaming tracking metrics of the controlled phases (take-off and trajectory) of one vehicle."""

    def __init__(self, window: tuple[float, float], control_dt: float) -> None:
        self.window = window
        self.k = 0
        self.last_t = 0.0
        self._metrics = MetricsRecorder(0, 1, 0, [window], control_dt)
        self._x = np.zeros((1, 17))

    def record(self, t: float, est: Estimate, ref: Reference, cmd: Command) -> None:
        """One control step at controller time t [s]."""
        x = self._x[0]
        x[0:3], x[3:6], x[6:10], x[10:13] = est.p_enu[0], est.v_enu[0], est.q_enu_flu[0], est.omega_flu[0]
        self._metrics.observe(self.k, t, self._x, ref, cmd, math.inf)
        self.k += 1
        self.last_t = t

    def metrics(self) -> dict[str, float]:
        """metrics() names (pos_rms_m, pos_max_m, vel_rms_m/s, att_rms_deg, ...) -> value over the window; NaN if
        the window was never reached; plus saturated_s over every recorded step."""
        rows = self._metrics._metrics([self.window])
        (label,) = [key for key in rows if key != "run"]
        out = {name: float(values[0]) for name, values in rows[label].items()}
        out["saturated_s"] = float(rows["run"]["saturated_s"][0])
        return out


@dataclass
class FlightSummary:
    """What the app prints at the end of every flight, whatever ended it."""

    controlled_s: float = 0.0             # time under the controller (take-off + trajectory) [s, vehicle time]
    takeoff_s: float = 0.0                # of which take-off
    tracked_s: float = 0.0                # of which the trajectory phase actually flown
    landing_s: float = math.nan           # from the Land command to landed / disarmed [s, vehicle time]
    tracking: dict[str, float] = field(default_factory=dict)   # metrics() names -> value, trajectory window
    control_steps: int = 0
    deadline_misses: int = 0              # fixed-rate slots with no setpoint (0 in lockstep)
    stale_steps: int = 0                  # steps that held the last command for stale telemetry
    messages_received: int = 0
    messages_sent: int = 0
    messages_lost: int = 0                # sequence gaps (Link stats)
    link_errors: int = 0                  # dropped frames: CRC, junk, signing refusals ... (Link stats)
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
        out.append(f"timing: {self.control_steps} control steps, {self.deadline_misses} deadline misses, "
                   f"{self.stale_steps} held on stale telemetry")
        out.append(f"link: {self.messages_received} received, {self.messages_sent} sent, {self.messages_lost} lost "
                   f"({self.loss_pct:.2f} %), {self.link_errors} dropped as invalid")
        return out
