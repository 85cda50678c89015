"""The flight sequence's pure parts: phase timing, vehicle status from telemetry, the shutdown plan."""
from __future__ import annotations

import math

import pytest

from mavlink_bridge import mavlink, messages, px4
from mavlink_bridge.px4 import Px4Mode
from offboard.flight.core.sequencer import (SETPOINT_OF_PHASE, FlightPlan, Phase, SetpointKind, ShutdownStep,
                                            VehicleStatus, shutdown_plan, start_refusal, type_refusal)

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
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 3.0) == ["mode OFFBOARD"]
    assert not s.armed, "one heartbeat does not arm it"
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 3.5) == ["armed"]
    assert s.armed and s.mode is Px4Mode.OFFBOARD and s.heartbeat_age_s(5.0) == pytest.approx(1.5)
    unknown = px4.heartbeat(Px4Mode.OFFBOARD, True)
    unknown.custom_mode = 99 << 16
    assert s.on_heartbeat(unknown, 4.0) == ["mode custom 0x630000"] and s.mode is None


def test_only_multicopters_are_flown():
    assert status().is_multicopter and status(mav_type=mavlink.MAV_TYPE_HEXAROTOR).is_multicopter
    assert not status(mav_type=mavlink.MAV_TYPE_FIXED_WING).is_multicopter
    assert not VehicleStatus().is_multicopter
    assert type_refusal(status(), (1, 1)) is None
    assert type_refusal(status(mav_type=mavlink.MAV_TYPE_FIXED_WING), (1, 1)) == \
        "vehicle 1/1 is MAV_TYPE_FIXED_WING, not a multicopter: refusing to fly it"
    assert type_refusal(status(mav_type=200), (3, 1)) == \
        "vehicle 3/1 is MAV_TYPE 200, not a multicopter: refusing to fly it"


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


def test_one_disarmed_heartbeat_never_ends_a_flight():
    """Issue 17: a single disarmed HEARTBEAT (forged, or a corrupted one) made the app land nothing and report
    "landed and disarmed" with the vehicle hovering: the change needs a second heartbeat or the land detector."""
    s = status(landed=IN_AIR)
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 1.0) == []
    assert s.armed and s.airborne and not s.on_ground
    assert shutdown_plan(s) == (ShutdownStep.LAND, ShutdownStep.WAIT_LANDED, ShutdownStep.DISARM)
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 2.0) == []     # the genuine one overrules it
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 3.0) == [] and s.armed


def test_disarmed_heartbeats_in_a_row_are_not_believed_while_the_land_detector_says_airborne():
    """Issue 28: a 50 Hz forged stream gives two disarmed heartbeats in a row; a disarm needs a second message to
    agree, the land detector's. Said once, then believed as soon as the land detector says on ground."""
    s = status(landed=IN_AIR)
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 1.0) == []
    doubt = ["HEARTBEATs say disarmed, the land detector says in the air: not believed"]
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 1.02) == doubt and s.armed and not s.down
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 1.04) == [] and s.armed, "said once"
    assert shutdown_plan(s) == (ShutdownStep.LAND, ShutdownStep.WAIT_LANDED, ShutdownStep.DISARM)
    s.landed_state = ON_GROUND
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 2.0) == ["disarmed"] and s.down
    t = status(landed=mavlink.MAV_LANDED_STATE_UNDEFINED)      # no land detector: two heartbeats, as before
    t.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 1.0)
    assert t.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, False), 2.0) == ["disarmed"] and t.down


def test_a_disarm_on_the_ground_or_an_acked_arming_takes_effect_at_once():
    s = status(landed=ON_GROUND)
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.AUTO_LAND, False), 1.0) == ["disarmed", "mode AUTO.LAND"]
    assert s.on_arming_accepted(True) == ["armed"] and s.armed
    assert s.on_heartbeat(px4.heartbeat(Px4Mode.AUTO_LAND, True), 2.0) == [], "already known from the ACK"
    assert s.on_arming_accepted(False) == ["disarmed"] and s.on_ground


def test_a_vehicle_armed_or_in_the_air_is_not_started_on():
    """Issue 17: an app started while the plant finished a failsafe landing reported a flight it never flew."""
    landing = start_refusal(status(mode=Px4Mode.AUTO_LAND, armed=True, landed=mavlink.MAV_LANDED_STATE_LANDING))
    assert landing.startswith("the vehicle is already armed (mode AUTO.LAND)")
    flying = start_refusal(status(mode=Px4Mode.POSCTL, armed=False, landed=IN_AIR))
    assert "MAV_LANDED_STATE_IN_AIR" in flying and "refusing" in flying
    assert start_refusal(status(mode=Px4Mode.AUTO_LAND, armed=False, landed=ON_GROUND)) is None
    assert start_refusal(status(armed=False)) is None
