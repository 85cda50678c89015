"""The shutdown sequence (offboard.flight.shutdown), driven directly: a vehicle status in, the commands it sends, the lines
it says and the problem it returns out.

`Vehicle` below is the shutdown's FlightPort with scripted answers: it stands in for the app's command path and
control loop, which need a vehicle at the other end of a socket (that path is flown for real, every cause of a
shutdown included, in tests/test_offboard_flight.py and the reliability suite). Everything else is real: the
VehicleStatus from real HEARTBEAT and EXTENDED_SYS_STATE messages, the shutdown plan, the Ending, the judge.
"""
from __future__ import annotations

import asyncio
import math

import pytest

from mavlink_bridge import mavlink, messages, px4
from mavlink_bridge.px4 import Px4Mode
from offboard.flight.core.ending import Ending
from offboard.flight.core.flight_types import Cause, FlightError
from offboard.flight.core.outcome import OutcomeJudge
from offboard.flight.core.sequencer import Phase, VehicleStatus
from offboard.flight.core.summary import FlightSummary
from offboard.flight.shutdown import AUTO_LAND_PARAMS, Shutdown, emergency_land

SET_MODE, NAV_LAND, ARM_DISARM = (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_LAND,
                                  mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
LANDING_S = 12.5                       # how long the scripted vehicle takes to land


def flying(mode=Px4Mode.OFFBOARD) -> VehicleStatus:
    status = VehicleStatus()
    status.on_heartbeat(px4.heartbeat(mode, True), 0.0)
    status.on_extended_sys_state(messages.extended_sys_state(landed_state=mavlink.MAV_LANDED_STATE_IN_AIR))
    return status


class Vehicle:
    """The FlightPort (module docstring): `refuses` the commands whose ids it holds; lands LANDING_S after a step
    wait begins unless `lands` is False (then the wait times out), or raises FlightError when `lost`."""

    def __init__(self, status: VehicleStatus, refuses=(), lands=True, lost=False) -> None:
        self.status, self.phase, self.summary = status, Phase.TRACK, FlightSummary()
        self.refuses, self.lands, self.lost = set(refuses), lands, lost
        self.t = 40.0
        self.sent: list[tuple[int, str, bool]] = []
        self.lines: list[tuple[str, str]] = []

    def event(self, text: str, level: str = "INFO") -> None:
        self.lines.append((level, text))

    def flight_time(self) -> float:
        return self.t

    async def command(self, command, params, what, *, quick=False) -> None:
        self.sent.append((command, what, quick))
        if command in self.refuses:
            raise FlightError(Cause.REFUSED, f"{what} failed: denied")

    async def step_until(self, predicate, timeout_s=None) -> bool:
        if self.lost:
            raise FlightError(Cause.LOST, "vehicle lost")
        if not self.lands:
            return False
        self.t += LANDING_S
        self.status.on_extended_sys_state(messages.extended_sys_state(landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND))
        return predicate(self.t)


def shut_down(vehicle: Vehicle, cause=Cause.DONE, silent=False) -> str:
    return asyncio.run(Shutdown(vehicle).run(cause, silent, land_timeout_s=90.0))


def test_a_flight_done_lands_waits_for_the_ground_and_disarms():
    vehicle = Vehicle(flying())
    assert shut_down(vehicle) == ""
    assert vehicle.sent == [(SET_MODE, "switching to AUTO.LAND", False), (ARM_DISARM, "disarming", False)]
    assert vehicle.lines == [("INFO", "landing (AUTO.LAND)"), ("INFO", "disarm accepted")]
    assert vehicle.summary.landing_s == LANDING_S and vehicle.phase is Phase.DISARM
    assert not vehicle.status.armed


def test_a_refused_land_mode_falls_back_on_nav_land():
    vehicle = Vehicle(flying(), refuses={SET_MODE})
    assert shut_down(vehicle) == ""
    assert [c for c, _, _ in vehicle.sent] == [SET_MODE, NAV_LAND, ARM_DISARM]
    assert ("WARN", "switching to AUTO.LAND failed: denied; trying NAV_LAND") in vehicle.lines


def test_a_lost_vehicle_gets_one_quick_land_and_no_wait():
    vehicle = Vehicle(flying())
    assert shut_down(vehicle, Cause.LOST) == ""
    assert vehicle.sent == [(SET_MODE, "switching to AUTO.LAND", True)]      # no wait, no disarm
    refusing = Vehicle(flying(), refuses={SET_MODE})
    assert shut_down(refusing, Cause.LOST) == ("switching to AUTO.LAND failed: denied; the vehicle's own failsafe "
                                               "is in charge")
    assert [c for c, _, _ in refusing.sent] == [SET_MODE]                    # no NAV_LAND either


def test_a_silent_lost_vehicle_is_sent_nothing():
    vehicle = Vehicle(flying())
    assert shut_down(vehicle, Cause.LOST, silent=True) == "the vehicle is silent: its own failsafe is in charge"
    assert vehicle.sent == [] and vehicle.lines == []


def test_a_vehicle_landing_by_itself_is_followed_not_commanded():
    vehicle = Vehicle(flying(Px4Mode.AUTO_LAND))
    assert shut_down(vehicle, Cause.REFUSED) == ""
    assert vehicle.sent == [(ARM_DISARM, "disarming", False)]
    assert vehicle.lines[0] == ("INFO", "following the vehicle's own landing")
    assert vehicle.summary.landing_s == LANDING_S


@pytest.mark.parametrize("vehicle, problem", [
    (Vehicle(flying(), lands=False), "not landed 90 s after the Land command"),
    (Vehicle(flying(), lost=True), "the landing could not be followed: the vehicle's own failsafe is in charge"),
    (Vehicle(flying(), refuses={SET_MODE, NAV_LAND}), "NAV_LAND failed: denied"),
])
def test_what_stops_the_shutdown_is_its_problem(vehicle, problem):
    assert shut_down(vehicle) == problem
    assert ARM_DISARM not in [c for c, _, _ in vehicle.sent] and math.isnan(vehicle.summary.landing_s)


def test_a_refused_disarm_is_a_problem_only_while_armed():
    on_ground = VehicleStatus()
    on_ground.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 0.0)
    on_ground.on_extended_sys_state(messages.extended_sys_state(landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND))
    vehicle = Vehicle(on_ground, refuses={ARM_DISARM})
    assert shut_down(vehicle) == "disarming failed: denied"
    assert shut_down(Vehicle(VehicleStatus())) == ""                         # disarmed already: nothing to do


def test_the_conclusion_says_the_problem_and_hands_the_judges_verdict_to_the_ending():
    vehicle, ending = Vehicle(flying()), Ending()
    judge = OutcomeJudge(ground_z_enu=0.0)
    judge.observe(Phase.TAKEOFF, 1.0, 0.0, 0.0, armed=True)      # it stayed on the ground: "never took off"
    Shutdown(vehicle).conclude(Cause.DONE, "", ending, judge, interrupts=0, signal="Ctrl-C", taken_over=False)
    verdict = judge.verdict()
    assert verdict is not None and vehicle.summary.outcome == verdict and vehicle.lines == [("WARN", verdict)]
    assert ending.result() == (Cause.GROUND, verdict)
    refused, ending = Vehicle(flying()), Ending()
    Shutdown(refused).conclude(Cause.DONE, "disarming failed", ending, None, interrupts=0, signal="Ctrl-C",
                               taken_over=False)
    assert refused.lines == [("WARN", "disarming failed")] and ending.result() == (Cause.REFUSED, "disarming failed")


def test_the_emergency_land_is_one_land_command_to_an_armed_vehicle_only():
    sent = []
    emergency_land(sent.append, armed=True, target=(1, 1))
    emergency_land(sent.append, armed=False, target=(1, 1))
    emergency_land(sent.append, armed=True, target=None)
    assert len(sent) == 1 and sent[0].command == SET_MODE
    assert (sent[0].param1, sent[0].param2, sent[0].param3) == AUTO_LAND_PARAMS
    assert (sent[0].target_system, sent[0].target_component) == (1, 1)
