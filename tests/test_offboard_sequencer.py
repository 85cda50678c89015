"""The flight sequence's pure parts: phase timing, vehicle status from telemetry, the shutdown plan."""
from __future__ import annotations

import math

import pytest

from mavlink_bridge import mavlink, messages, px4
from mavlink_bridge.px4 import Px4Mode
from offboard.sequencer import (SETPOINT_OF_PHASE, FlightPlan, Phase, SetpointKind, ShutdownStep, VehicleStatus,
                                shutdown_plan)

ON_GROUND, IN_AIR = mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR


def status(mode=Px4Mode.OFFBOARD, armed=True, landed=None, mav_type=mavlink.MAV_TYPE_QUADROTOR) -> VehicleStatus:
    s = VehicleStatus()
    s.on_heartbeat(px4.heartbeat(mode, armed, mav_type=mav_type), 0.0)
    if landed is not None:
        s.on_extended_sys_state(messages.extended_sys_state(landed_state=landed))
    return s


def test_phases_after_arming_follow_the_plan():
    plan = FlightPlan(takeoff_s=4.0, track_s=30.0)
    assert [plan.phase_after_arming(t) for t in (0.0, 3.999, 4.0, 33.999, 34.0)] == \
        [Phase.TAKEOFF, Phase.TAKEOFF, Phase.TRACK, Phase.TRACK, Phase.DONE]
    assert plan.controlled_s == 34.0


def test_setpoints_stream_from_before_the_mode_switch_to_the_end_of_the_landing():
    kinds = [SETPOINT_OF_PHASE[p] for p in Phase]
    assert kinds == [SetpointKind.NONE, SetpointKind.IDLE, SetpointKind.IDLE, SetpointKind.IDLE,
                     SetpointKind.CONTROL, SetpointKind.CONTROL, SetpointKind.HOLD, SetpointKind.HOLD,
                     SetpointKind.NONE]


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_a_plan_with_a_bad_duration_is_refused(bad):
    with pytest.raises(ValueError, match="track_s"):
        FlightPlan(takeoff_s=1.0, track_s=bad)


def test_heartbeats_report_arming_and_mode_changes_once():
    s = VehicleStatus()
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.AUTO_LOITER, False), 1.0) == ["mode AUTO.LOITER"]
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.AUTO_LOITER, False), 2.0) == []
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 3.0) == ["armed", "mode OFFBOARD"]
    assert s.armed and s.mode is Px4Mode.OFFBOARD and s.heartbeat_age_s(4.5) == pytest.approx(1.5)
    unknown = px4.heartbeat(Px4Mode.OFFBOARD, True)
    unknown.custom_mode = 99 << 16
    assert s.on_heartbeat(unknown, 4.0) == ["mode custom 0x630000"] and s.mode is None


def test_only_multicopters_are_flown():
    assert status().is_multicopter and status(mav_type=mavlink.MAV_TYPE_HEXAROTOR).is_multicopter
    assert not status(mav_type=mavlink.MAV_TYPE_FIXED_WING).is_multicopter
    assert not VehicleStatus().is_multicopter


def test_statustext_is_kept_for_refusal_messages():
    s = VehicleStatus()
    assert s.on_statustext(messages.statustext("Arming denied: No offboard signal")) == \
        "Arming denied: No offboard signal"
    assert list(s.texts) == ["Arming denied: No offboard signal"]


def test_shutdown_lands_an_airborne_vehicle_then_waits_and_disarms():
    assert shutdown_plan(status(landed=IN_AIR)) == (ShutdownStep.LAND, ShutdownStep.WAIT_LANDED,
                                                   ShutdownStep.DISARM)
    assert shutdown_plan(status()) == (ShutdownStep.LAND, ShutdownStep.WAIT_LANDED, ShutdownStep.DISARM), \
        "without a land detector an armed vehicle counts as airborne"


def test_shutdown_of_a_vehicle_already_landing_or_on_the_ground():
    assert shutdown_plan(status(Px4Mode.AUTO_LAND, landed=IN_AIR)) == (ShutdownStep.WAIT_LANDED,
                                                                       ShutdownStep.DISARM)
    assert shutdown_plan(status(landed=ON_GROUND)) == (ShutdownStep.DISARM,)
    assert shutdown_plan(status(armed=False, landed=ON_GROUND)) == ()
    assert status(armed=False).on_ground and status(landed=ON_GROUND).on_ground
    assert not status(landed=IN_AIR).on_ground
