"""The link supervisor wired to a flight (offboard.flight.link_watch), driven directly: real telemetry into a real
estimator and intake, real HEARTBEATs through the MAVLink codec (mavlink_bridge.Link, no socket), and what the
flight is told to do out (abort, lines). The supervisor's rules themselves: tests/test_offboard_supervisor.py."""
from __future__ import annotations

import asyncio
import math

import pytest

from mavlink_bridge import Link, messages, px4
from mavlink_bridge.px4 import Px4Mode
from offboard.flight.core.estimator import Estimator
from offboard.flight.core.flight_types import Cause
from offboard.flight.core.intake import TelemetryIntake
from offboard.flight.core.sequencer import Phase, VehicleStatus
from offboard.flight.core.supervisor import TAKEOVER_CONFIRM_S, Finding, LinkSupervisor, Verdict
from offboard.flight.link_watch import LinkTimes, LinkWatch

G = 9.81


class Flight:
    """What the watch acts on: the causes it ends the flight with and the lines it says."""

    def __init__(self) -> None:
        self.aborts: list[tuple[Cause, str]] = []
        self.lines: list[tuple[str, str]] = []
        self.aborted = asyncio.Event()

    def abort(self, cause: Cause, reason: str) -> None:
        self.aborts.append((cause, reason))
        self.aborted.set()

    def event(self, text: str, level: str = "INFO") -> None:
        self.lines.append((level, text))


def watch(lockstep: bool = False, clock=lambda: 0.0) -> tuple[LinkWatch, Flight]:
    flight, estimator = Flight(), Estimator(G)
    intake = TelemetryIntake(estimator, flight.event)
    return LinkWatch(LinkSupervisor(lockstep), LinkTimes(), VehicleStatus(), intake, flight.abort, flight.event,
                     clock), flight


def from_vehicle(msg, sysid: int = 1, compid: int = 1):
    """`msg` as the app receives it from (sysid, compid): encoded and decoded by the real MAVLink link."""
    return Link(245, 190).receive_datagram(Link(sysid, compid).encode(msg))[0]


def odometry(usec: int, x: float = 0.0):
    return messages.odometry(time_usec=usec, position_ned=(x, 0.0, 0.0), q_ned_frd=(1.0, 0.0, 0.0, 0.0),
                             velocity_ned=(0.0, 0.0, 0.0), rates_frd=(0.0, 0.0, 0.0))


def imu(usec: int):
    return messages.highres_imu(time_usec=usec, acc_frd=(0.0, 0.0, -G), gyro_frd=(0.0, 0.0, 0.0))


def test_a_lost_or_taken_over_vehicle_ends_the_flight_and_anything_else_is_a_line():
    w, flight = watch()
    w.act(None)
    w.act(Finding(Verdict.LOST, "vehicle lost: no HEARTBEAT for 1.6 s"))
    assert flight.aborts == [(Cause.LOST, "vehicle lost: no HEARTBEAT for 1.6 s")] and not w.taken_over
    w.act(Finding(Verdict.TAKEN_OVER, "the vehicle disarmed during the track"))
    assert flight.aborts[-1] == (Cause.REFUSED, "the vehicle disarmed during the track") and w.taken_over
    for verdict in (Verdict.STALE, Verdict.HEARTBEAT_GAP, Verdict.DEADLINES, Verdict.HEARTBEAT_IGNORED):
        w.act(Finding(verdict, verdict.value))
    w.act(Finding(Verdict.FRESH, "telemetry back"))
    assert flight.lines == [("WARN", "stale"), ("WARN", "heartbeat gap"), ("WARN", "deadlines"),
                            ("WARN", "heartbeat ignored"), ("INFO", "telemetry back")]
    assert len(flight.aborts) == 2


def test_the_observation_is_what_the_app_saw():
    w, _ = watch()
    assert w.observation().odometry_usec == -1 and w.observation().heartbeat_rx_s is None
    w.intake.on_imu(imu(10_000), 1.0)
    w.intake.on_odometry(odometry(10_000), 1.001)
    w.intake.on_odometry(odometry(14_000, x=math.nan), 1.005)          # refused: a sensor fault
    w.times.last_rx_s, w.times.last_tx_s, w.times.heartbeat_usec = 1.005, 1.002, 9_000
    w.status.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 0.9)
    obs = w.observation()
    assert (obs.armed, obs.last_rx_s, obs.last_tx_s, obs.heartbeat_rx_s, obs.heartbeat_usec) == \
        (True, 1.005, 1.002, 0.9, 9_000)
    assert (obs.odometry_usec, obs.odometry_rx_s, obs.imu_rx_s) == (10_000, 1.001, 1.0)
    assert obs.refusing == frozenset({"ODOMETRY"}) and obs.last_refusal == w.intake.estimator.last_refusal != ""


def test_another_component_of_the_vehicles_system_is_not_its_autopilot():
    w, flight = watch()
    assert w.admit((1, 1), from_vehicle(px4.heartbeat(Px4Mode.OFFBOARD, True)))
    assert not w.admit((1, 1), from_vehicle(px4.heartbeat(Px4Mode.OFFBOARD, False), compid=154))
    assert flight.lines == [("WARN", "ignored a HEARTBEAT from 1/154: the vehicle's autopilot is 1/1 (1 so far)")]


def test_a_heartbeat_updates_the_status_says_what_changed_and_stamps_the_telemetry_time():
    w, flight = watch()
    w.on_heartbeat(from_vehicle(px4.heartbeat(Px4Mode.AUTO_LOITER, False)), 1.0, odometry_usec=700_000)
    assert w.status.mode is Px4Mode.AUTO_LOITER and w.status.last_heartbeat_s == 1.0
    assert w.times.heartbeat_usec == 700_000 and flight.lines == [("INFO", "mode AUTO.LOITER")]


@pytest.mark.parametrize("phase, taken", [(Phase.TRACK, True), (Phase.TAKEOFF, True), (Phase.LAND, False)])
def test_a_vehicle_that_leaves_offboard_while_controlled_was_taken_over(phase, taken):
    w, flight = watch()
    t = 0.0
    for mode, armed in [(Px4Mode.OFFBOARD, True)] * 2 + [(Px4Mode.AUTO_LOITER, True)] * 4:
        w.on_heartbeat(from_vehicle(px4.heartbeat(mode, armed)), t, odometry_usec=round(t * 1e6))
        w.check_take_over(t, phase)
        t += TAKEOVER_CONFIRM_S / 2
    assert w.taken_over is taken
    assert flight.aborts == ([(Cause.REFUSED, f"the vehicle left OFFBOARD for AUTO.LOITER during the {phase.value}: "
                                              f"its failsafe or another client took over")] if taken else [])


def test_the_watch_checks_by_itself_and_ends_the_flight_of_a_vehicle_gone_silent():
    async def scenario() -> Flight:
        clock = iter(range(1000)).__next__              # 1 s later at every check: silent for ever
        w, flight = watch(clock=lambda: float(clock()))
        w.status.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 0.0)
        w.intake.on_imu(imu(1_000), 0.0)
        w.intake.on_odometry(odometry(1_000), 0.0)
        w.times.last_rx_s = 0.0
        task = asyncio.create_task(w.run())
        try:
            async with asyncio.timeout(10.0):
                await flight.aborted.wait()
        finally:
            task.cancel()
        return flight

    flight = asyncio.run(scenario())
    assert flight.aborts[0] == (Cause.LOST, "telemetry lost: no ODOMETRY for 1.00 s")   # at the second check
