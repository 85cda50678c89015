"""What a flight of the offboard app is given and what it returns: `FlightSetup`, `FlightHook`, `FlightOutcome`,
the causes of its end and their exit codes (docs/offboard-app.md). `offboard.flight.app` flies it."""
from __future__ import annotations

import enum
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from offboard.controllers.base import Command, Controller, Reference, Trajectory
from offboard.flight.core.guard import GuardLimits
from offboard.flight.core.setpoints import SetpointMode
from offboard.flight.core.summary import FlightSummary
from sitl_plant.vehicle.params import VehicleParams


@dataclass
class LoopStats:
    """Timing of the control loop (wall clock)."""

    steps: int = 0
    deadline_misses: int = 0
    stale_steps: int = 0
    long_gaps: int = 0               # controller updates after a gap > CONTROL_DT_MAX_S, integrated as one period
    lateness_s: array = field(default_factory=lambda: array("d"))   # fixed rate: wake-up time minus its slot
    compute_s: array = field(default_factory=lambda: array("d"))    # one step's work
    rtt_s: array = field(default_factory=lambda: array("d"))        # lockstep: setpoint sent -> next sample


# --- exit codes (docs/offboard-app.md) ---------------------------------------------------------------------------
EXIT_OK = 0               # flown, landed and disarmed
EXIT_ERROR = 1            # internal error (a controller that fails in flight exits EXIT_DIVERGED)
EXIT_USAGE = 2            # bad command line, file or value, or the port in use (nothing was sent)
EXIT_NO_VEHICLE = 3       # no autopilot heartbeat, no telemetry, or not a multicopter
EXIT_REFUSED = 4          # the vehicle refused or did not answer a step, or did not land / disarm in time
EXIT_LOST = 5             # vehicle lost (no HEARTBEAT for 1.5 s, nothing at all for 0.5 s), or no ODOMETRY for 0.5 s
EXIT_DIVERGED = 6         # the divergence guard or a failed controller stopped the flight: landed and disarmed
EXIT_GROUND = 7           # not flown as reported: ground contact, a hard landing, or it never took off (offboard.flight.core.outcome)
EXIT_TRACKING = 8         # `offboard simulate`: every vehicle flew, but one's position RMS is above --max-rms
EXIT_INTERRUPTED = 130    # Ctrl-C (128 + SIGINT): the vehicle was landed and disarmed

# For the first autopilot HEARTBEAT. Generous: a cold `sitl-plant` compiles its numba kernels before its first
# HEARTBEAT (63 s on a loaded 2-core machine, docs/performance.md), and a user starting the two by hand must not
# see the app give up meanwhile; a line every CONNECT_NOTICE_PERIOD_S says it is waiting and Ctrl-C stops it.
CONNECT_TIMEOUT_S = 300.0
CONNECT_NOTICE_PERIOD_S = 5.0


class Cause(enum.Enum):
    """Why a flight ended; each maps to one exit code."""

    DONE = EXIT_OK
    ERROR = EXIT_ERROR
    USAGE = EXIT_USAGE             # the app's port could not be bound (in use): nothing was sent
    NO_VEHICLE = EXIT_NO_VEHICLE
    REFUSED = EXIT_REFUSED
    LOST = EXIT_LOST
    DIVERGED = EXIT_DIVERGED
    GROUND = EXIT_GROUND           # the outcome judge (offboard.flight.core.outcome) refused to call the flight complete
    INTERRUPTED = EXIT_INTERRUPTED


class FlightError(Exception):
    """A flight step failed; `cause` says how, the message is the one-line reason."""

    def __init__(self, cause: Cause, message: str):
        super().__init__(message)
        self.cause = cause


class FlightHook(Protocol):
    """The app's logging hook (offboard.logs.recorder.FlightRecorder implements it)."""

    def on_tick(self, t: float, est, ref: Reference, cmd: Command, controller: Controller,
                link_stats: Callable[[], dict]) -> None:
        """One control step: the estimate, reference and command of vehicle 0, the controller that made it (its
        signals are read only for the steps a hook keeps) and the link statistics as a zero-argument callable."""
    # t: the vehicle's time [s] of the text (its last telemetry sample), None when there was none yet
    def on_event(self, text: str, level: str = "INFO", t: float | None = None) -> None: ...
    def on_statustext(self, text: str, level: str = "INFO", t: float | None = None) -> None: ...
    def flush(self) -> None: ...


class NullHook:
    """No logging: what the app uses without a hook (and then skips building `on_tick`'s arguments)."""

    def on_tick(self, *args) -> None:
        pass

    def on_event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        pass

    def on_statustext(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        pass

    def flush(self) -> None:
        pass


@dataclass(frozen=True)
class FlightSetup:
    """Everything a flight needs that can be checked before a socket opens (`offboard.cli` builds it)."""

    endpoint: str                       # "udpin:127.0.0.1:14540" or "udpout:HOST:PORT" (mavlink_bridge.transport)
    nominal: VehicleParams              # the controller's (nominal) parameters
    controller: Controller
    trajectory: Trajectory              # before take-off is prepended
    duration_s: float                   # trajectory phase [s]
    rate_hz: float = 250.0              # control rate (fixed-rate mode) and requested telemetry rate
    mode: SetpointMode = SetpointMode.ACTUATOR
    lockstep: bool = False
    signing_key: bytes | None = None
    connect_timeout_s: float = CONNECT_TIMEOUT_S   # for the first autopilot HEARTBEAT
    prestream_s: float = 1.0
    guard: GuardLimits = GuardLimits()  # the divergence guard's limits (offboard.flight.core.guard)
    # The vehicle's address "HOST:PORT" for a bound endpoint: the app talks to it only (issue 28, docs/security.md);
    # None: the first sender of a whole frame (signed with the key, if any) is taken for the vehicle.
    peer: str | None = None


@dataclass
class FlightOutcome:
    code: int
    reason: str
    summary: FlightSummary
    loop: LoopStats
