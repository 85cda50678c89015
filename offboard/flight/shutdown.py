"""The shutdown of a flight: one path for every cause (flight done, Ctrl-C, vehicle or telemetry lost, refusal,
controller failure, the divergence guard, the vehicle leaving OFFBOARD by itself). Land if airborne, wait for the
ground, disarm; then the shutdown's problem and the outcome judge's verdict amend how the flight ended
(docs/offboard-app.md, "Failures and the shutdown").

The steps are `offboard.flight.core.sequencer.shutdown_plan`'s. What they send and wait for goes through a `FlightPort`, which
`offboard.flight.app` provides: its commands and its control loop. So the sequence can be driven without a socket.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

from mavlink_bridge import Px4Mode, mavlink, messages
from offboard.flight.core.ending import Ending
from offboard.flight.core.flight_types import Cause, FlightError
from offboard.flight.core.outcome import OutcomeJudge
from offboard.flight.core.sequencer import Phase, ShutdownStep, VehicleStatus, shutdown_plan
from offboard.flight.core.summary import FlightSummary

BASE_MODE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
AUTO_LAND_PARAMS = (BASE_MODE_CUSTOM, Px4Mode.AUTO_LAND.main, Px4Mode.AUTO_LAND.sub)   # DO_SET_MODE AUTO.LAND


class FlightPort(Protocol):
    """What the shutdown needs of the flight: its vehicle status, phase, summary and lines, its commands, and its
    control loop, which keeps sending setpoints (HOLD) while the shutdown waits."""

    status: VehicleStatus
    phase: Phase
    summary: FlightSummary

    def event(self, text: str, level: str = "INFO") -> None: ...

    def flight_time(self) -> float:
        """[s]: telemetry time in lockstep, the monotonic clock in real time."""

    async def command(self, command: int, params: Sequence[float], what: str, *, quick: bool = False) -> None:
        """Send `command` and wait for ACCEPTED; FlightError(REFUSED) with one line otherwise (`quick`: one try)."""

    async def step_until(self, predicate: Callable[[float], bool], timeout_s: float | None = None) -> bool:
        """Let the control loop run until a step satisfies `predicate(t)`; False on a wall-clock timeout;
        FlightError once the vehicle is lost."""


class Shutdown:
    """The shutdown sequence of one flight (module docstring)."""

    def __init__(self, flight: FlightPort) -> None:
        self.flight = flight
        self.t_land: float | None = None      # flight time of the Land command, or of following the vehicle's own

    async def run(self, cause: Cause, silent: bool, land_timeout_s: float) -> str:
        """Leave the vehicle on the ground and disarmed after `cause`; `silent`: nothing has come from the vehicle
        for TELEMETRY_LOST_S. Returns the problem that stopped it, or ''."""
        lost = cause is Cause.LOST
        for step in shutdown_plan(self.flight.status):
            if step is ShutdownStep.LAND and lost and silent:
                return "the vehicle is silent: its own failsafe is in charge"   # nothing would reach it
            if step is ShutdownStep.LAND:
                problem = await self._land(quick=lost)
            elif step is ShutdownStep.WAIT_LANDED and not lost:
                problem = await self._wait_landed(land_timeout_s)
            elif step is ShutdownStep.DISARM and self.flight.status.armed and not lost:
                problem = await self._disarm()
            else:
                continue
            if problem:
                return problem
        return ""

    async def _land(self, quick: bool) -> str:
        """AUTO.LAND, else (unless `quick`: the vehicle is lost) NAV_LAND; the problem or ''."""
        flight = self.flight
        flight.phase = Phase.LAND
        self.t_land = flight.flight_time()
        flight.event("landing (AUTO.LAND)")
        try:
            await flight.command(mavlink.MAV_CMD_DO_SET_MODE, AUTO_LAND_PARAMS, "switching to AUTO.LAND", quick=quick)
            return ""
        except FlightError as first:
            if quick:
                return f"{first}; the vehicle's own failsafe is in charge"
            flight.event(f"{first}; trying NAV_LAND", "WARN")
        try:
            await flight.command(mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan],
                                 "NAV_LAND")
            return ""
        except FlightError as exc:
            return str(exc)

    async def _wait_landed(self, land_timeout_s: float) -> str:
        """Until the vehicle is on the ground (the summary's landing time), or the problem."""
        flight = self.flight
        if self.t_land is None:                   # landing already (its failsafe, another client): no Land sent
            flight.phase, self.t_land = Phase.LAND, flight.flight_time()
            flight.event("following the vehicle's own landing")
        try:
            landed = await flight.step_until(lambda t: flight.status.on_ground, land_timeout_s)
        except FlightError:
            return "the landing could not be followed: the vehicle's own failsafe is in charge"
        if not landed:
            return f"not landed {land_timeout_s:g} s after the Land command"
        flight.summary.landing_s = flight.flight_time() - self.t_land
        return ""

    async def _disarm(self) -> str:
        flight = self.flight
        flight.phase = Phase.DISARM
        try:
            await flight.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0], "disarming")
            flight.event("disarm accepted")
            flight.status.on_arming_accepted(False)
        except FlightError as exc:
            if flight.status.armed:
                return str(exc)
        return ""

    def conclude(self, cause: Cause, problem: str, ending: Ending, judge: OutcomeJudge | None, *, interrupts: int,
                 signal: str, taken_over: bool) -> None:
        """After the shutdown for `cause`: its problem said, then `ending` amended by it and by the outcome judge's
        verdict (offboard.flight.core.outcome), which the summary gets too."""
        flight = self.flight
        if problem:
            flight.event(problem, "WARN")
        ending.after_shutdown(cause, problem, interrupts=interrupts, signal=signal, taken_over=taken_over,
                              down=flight.status.down)
        if judge is None:                         # the flight ended before its start position was known
            return
        flight.summary.touchdown_m_s = judge.touchdown_speed_m_s
        verdict = judge.verdict()
        if verdict is not None:
            flight.summary.outcome = verdict
            flight.event(verdict, "WARN")
            ending.after_judge(cause, verdict, judge.struck)


def emergency_land(send: Callable[[object], None], armed: bool, target: tuple[int, int] | None) -> None:
    """After an internal error stopped the loops: one unacknowledged Land command if the vehicle is armed."""
    if armed and target is not None:
        send(messages.command_long(mavlink.MAV_CMD_DO_SET_MODE, AUTO_LAND_PARAMS, target_system=target[0],
                                   target_component=target[1]))
