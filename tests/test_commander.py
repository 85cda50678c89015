"""The commander state machine, without sockets or sleeps: transitions as a table, then timed rules."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.px4 import Px4Mode
from sitl_plant.commander import (Arm, Commander, CommanderParams, Disarm, FailsafeAction, Land, OffboardSetpoint,
                                  SetMode, SetpointKind, Takeoff, TakeoffDone, Terminate, Tick)

OK = mavlink.MAV_RESULT_ACCEPTED
REJ = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
OFFBOARD = SetMode(CUSTOM, 6, 0)
HOLD = SetMode(CUSTOM, 4, 3)
LAND_MODE = SetMode(CUSTOM, 4, 6)
POSITION = SetMode(CUSTOM, 3, 0)
SP = OffboardSetpoint(SetpointKind.BODY_RATE)


def make(mode=Px4Mode.AUTO_LOITER, armed=False, landed=True, setpoint_t=None, mission_valid=False, **params):
    c = Commander(CommanderParams(**params), mode=mode, armed=armed, landed=landed, mission_valid=mission_valid)
    c.last_setpoint_t = setpoint_t
    if not landed:
        c.taken_off = armed
    return c


# (start state kwargs, event at t = 10 s, expected result, expected mode, expected armed, a text that must appear)
TRANSITIONS = [
    # mode changes while disarmed are always accepted (PX4), even OFFBOARD without a stream
    ({}, OFFBOARD, OK, Px4Mode.OFFBOARD, False, None),
    ({}, LAND_MODE, OK, Px4Mode.AUTO_LAND, False, None),
    ({}, POSITION, OK, Px4Mode.POSCTL, False, None),
    ({"mode": Px4Mode.OFFBOARD}, HOLD, OK, Px4Mode.AUTO_LOITER, False, None),
    # modes the plant cannot fly
    ({}, SetMode(CUSTOM, 1, 0), REJ, Px4Mode.AUTO_LOITER, False, "Switching to Manual is currently not available"),
    ({}, SetMode(CUSTOM, 4, 9), REJ, Px4Mode.AUTO_LOITER, False, "Precision Land"),
    # Mission and Return: accepted while disarmed (even without a mission, as PX4); armed, Mission needs one
    ({}, SetMode(CUSTOM, 4, 4), OK, Px4Mode.AUTO_MISSION, False, None),
    ({}, SetMode(CUSTOM, 4, 0), OK, Px4Mode.AUTO_MISSION, False, None),      # AUTO without a sub mode: Mission
    ({}, SetMode(CUSTOM, 4, 5), OK, Px4Mode.AUTO_RTL, False, None),
    ({"armed": True, "landed": False}, SetMode(CUSTOM, 4, 4), REJ, Px4Mode.AUTO_LOITER, True,
     "Switching to Mission is currently not available"),
    ({"armed": True, "landed": False, "mission_valid": True}, SetMode(CUSTOM, 4, 4), OK, Px4Mode.AUTO_MISSION,
     True, None),
    ({"armed": True, "landed": False}, SetMode(CUSTOM, 4, 5), OK, Px4Mode.AUTO_RTL, True, None),
    ({}, SetMode(CUSTOM, 4, 77), REJ, Px4Mode.AUTO_LOITER, False, "Unsupported auto mode"),
    ({}, SetMode(CUSTOM, 42, 0), REJ, Px4Mode.AUTO_LOITER, False, "Unsupported mode"),
    ({}, SetMode(0, 6, 0), OK, Px4Mode.AUTO_LOITER, False, None),       # no custom flag, no flags: no change
    # arming
    ({"mode": Px4Mode.OFFBOARD}, Arm(), REJ, Px4Mode.OFFBOARD, False, "Arming denied: No offboard signal"),
    ({"mode": Px4Mode.OFFBOARD, "setpoint_t": 9.5}, Arm(), OK, Px4Mode.OFFBOARD, True, "Armed by"),
    ({"mode": Px4Mode.OFFBOARD, "setpoint_t": 8.9}, Arm(), REJ, Px4Mode.OFFBOARD, False, "No offboard signal"),
    ({"mode": Px4Mode.OFFBOARD}, Arm(force=True), OK, Px4Mode.OFFBOARD, True, None),
    ({"mode": Px4Mode.AUTO_LAND}, Arm(), REJ, Px4Mode.AUTO_LAND, False, "Mode not suitable for arming"),
    ({"mode": Px4Mode.AUTO_RTL}, Arm(), REJ, Px4Mode.AUTO_RTL, False, "Mode not suitable for arming"),
    ({"mode": Px4Mode.AUTO_MISSION}, Arm(), REJ, Px4Mode.AUTO_MISSION, False, "Arming denied: No valid mission"),
    ({"mode": Px4Mode.AUTO_MISSION, "mission_valid": True}, Arm(), OK, Px4Mode.AUTO_MISSION, True, None),
    ({"mode": Px4Mode.AUTO_TAKEOFF}, Arm(), OK, Px4Mode.AUTO_TAKEOFF, True, None),
    ({"mode": Px4Mode.POSCTL}, Arm(), OK, Px4Mode.POSCTL, True, None),
    ({}, Arm(), OK, Px4Mode.AUTO_LOITER, True, None),
    ({"armed": True}, Arm(), OK, Px4Mode.AUTO_LOITER, True, None),
    # disarming
    ({"armed": True}, Disarm(), OK, Px4Mode.AUTO_LOITER, False, "Disarmed by external command"),
    ({"armed": True, "landed": False}, Disarm(), REJ, Px4Mode.AUTO_LOITER, True, "Disarming denied: not landed"),
    ({"armed": True, "landed": False}, Disarm(force=True), OK, Px4Mode.AUTO_LOITER, False, None),
    ({}, Disarm(), OK, Px4Mode.AUTO_LOITER, False, None),
    # after a disarm: the last mode the user chose that allows arming and is not Takeoff (Hold at boot)
    ({"armed": True, "mode": Px4Mode.AUTO_LAND}, Disarm(), OK, Px4Mode.AUTO_LOITER, False, None),
    ({"armed": True, "mode": Px4Mode.AUTO_RTL}, Disarm(), OK, Px4Mode.AUTO_LOITER, False, None),
    ({"armed": True, "mode": Px4Mode.AUTO_TAKEOFF}, Disarm(), OK, Px4Mode.AUTO_LOITER, False, None),
    # armed mode changes need the mode to be able to run
    ({"armed": True, "landed": False}, OFFBOARD, REJ, Px4Mode.AUTO_LOITER, True,
     "Switching to Offboard is currently not available"),
    ({"armed": True, "landed": False, "setpoint_t": 9.8}, OFFBOARD, OK, Px4Mode.OFFBOARD, True, None),
    ({"armed": True, "landed": False, "mode": Px4Mode.OFFBOARD, "setpoint_t": 9.8}, POSITION, OK, Px4Mode.POSCTL,
     True, None),
    # commands
    ({"armed": True, "landed": False}, Land(), OK, Px4Mode.AUTO_LAND, True, "Landing at current position"),
    ({}, Takeoff(), OK, Px4Mode.AUTO_TAKEOFF, False, None),
    ({"mode": Px4Mode.AUTO_TAKEOFF, "armed": True, "landed": False}, TakeoffDone(), None, Px4Mode.AUTO_LOITER,
     True, None),
    # proof of life is accepted in any mode and changes no state visible in the heartbeat
    ({}, SP, None, Px4Mode.AUTO_LOITER, False, None),
]


@pytest.mark.parametrize("start, event, result, mode, armed, text", TRANSITIONS)
def test_transition_table(start, event, result, mode, armed, text):
    c = make(**start)
    reply = c.handle(10.0, event)
    assert reply.result == result
    assert (c.mode, c.armed) == (mode, armed)
    texts = " | ".join(s.text for s in reply.texts)
    if text is not None:
        assert text in texts
    if result == REJ:
        assert reply.texts, "every refusal says why in a STATUSTEXT"


def fly_offboard(**params) -> Commander:
    """Armed in OFFBOARD, in the air since t = 1 s, last setpoint at t = 5 s."""
    c = make(**params)
    c.handle(0.0, SP)
    c.handle(0.0, OFFBOARD)
    assert c.handle(0.0, Arm()).result == OK
    for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0):   # a 2 Hz stream, in the air from t = 1 s
        c.handle(t, SP)
        c.handle(t, Tick(landed=t < 1.0))
    assert c.taken_off and not c.failsafe
    return c


def test_offboard_loss_lands_after_com_of_loss_t():
    c = fly_offboard()
    assert c.handle(5.99, Tick(False)).texts == () and c.mode is Px4Mode.OFFBOARD
    texts = c.handle(6.0, Tick(False)).texts
    assert c.mode is Px4Mode.AUTO_LAND and c.failsafe
    assert "Failsafe: offboard signal lost" in texts[0].text
    assert c.system_status == mavlink.MAV_STATE_CRITICAL
    # a resumed stream does not return to OFFBOARD by itself
    c.handle(6.5, SP)
    c.handle(6.6, Tick(False))
    assert c.mode is Px4Mode.AUTO_LAND
    # landing, then COM_DISARM_LAND later the vehicle disarms in STANDBY, back in the mode the user chose
    # (PX4's UserModeIntention::onDisarm: the failsafe's Land was never the user's intention)
    c.handle(20.0, Tick(True))
    c.handle(21.99, Tick(True))
    assert c.armed
    texts = c.handle(22.0, Tick(True)).texts
    assert not c.armed and "Disarmed by landing" in texts[-1].text
    assert (c.mode, c.system_status, c.failsafe) == (Px4Mode.OFFBOARD, mavlink.MAV_STATE_STANDBY, False)


def test_failsafe_hold_delay_then_action():
    c = fly_offboard(failsafe_hold_delay_s=3.0)
    c.handle(6.0, Tick(False))
    assert c.mode is Px4Mode.AUTO_LOITER and c.failsafe
    c.handle(8.99, Tick(False))
    assert c.mode is Px4Mode.AUTO_LOITER
    c.handle(9.0, Tick(False))
    assert c.mode is Px4Mode.AUTO_LAND


@pytest.mark.parametrize("action, mode", [(FailsafeAction.HOLD, Px4Mode.AUTO_LOITER),
                                          (FailsafeAction.POSITION, Px4Mode.POSCTL)])
def test_failsafe_actions(action, mode):
    c = fly_offboard(failsafe_action=action)
    c.handle(6.0, Tick(False))
    assert c.mode is mode and c.armed and c.failsafe


def test_failsafe_disarm_action_disarms_in_the_air():
    c = fly_offboard(failsafe_action=FailsafeAction.DISARM)
    c.handle(6.0, Tick(False))
    assert not c.armed


def test_user_takeover_clears_failsafe():
    c = fly_offboard()
    c.handle(6.0, Tick(False))
    assert c.handle(6.1, HOLD).result == OK
    assert not c.failsafe and c.system_status == mavlink.MAV_STATE_ACTIVE


def test_auto_disarm_preflight_without_takeoff():
    c = make()
    c.handle(0.0, Arm())
    c.handle(9.99, Tick(True))
    assert c.armed
    texts = c.handle(10.0, Tick(True)).texts
    assert not c.armed and "auto preflight disarming" in texts[-1].text


def test_preflight_disarm_does_not_apply_after_takeoff():
    c = make()
    c.handle(0.0, Arm())
    c.handle(2.0, Tick(False))
    assert c.taken_off
    c.handle(30.0, Tick(False))
    assert c.armed


def test_no_failsafe_while_disarmed_or_outside_offboard():
    c = make(mode=Px4Mode.OFFBOARD)
    c.handle(100.0, Tick(True))
    assert c.mode is Px4Mode.OFFBOARD and not c.failsafe
    c = make(armed=True, landed=False)
    c.handle(100.0, Tick(False))
    assert c.mode is Px4Mode.AUTO_LOITER and not c.failsafe


def test_heartbeat_fields():
    c = make()
    assert c.base_mode == CUSTOM | mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED \
        | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    assert c.mode.custom_mode == 0x03040000 and c.system_status == mavlink.MAV_STATE_STANDBY
    c = fly_offboard()
    assert c.base_mode == CUSTOM | mavlink.MAV_MODE_FLAG_SAFETY_ARMED      # body rates: no attitude control
    assert c.mode.custom_mode == 0x00060000 and c.system_status == mavlink.MAV_STATE_ACTIVE


def test_landed_state():
    c = make()
    assert c.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    c = make(mode=Px4Mode.AUTO_LAND, armed=True, landed=False)
    assert c.landed_state == mavlink.MAV_LANDED_STATE_LANDING
    c = make(mode=Px4Mode.AUTO_TAKEOFF, armed=True, landed=False)
    assert c.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
    c = make(armed=True, landed=False)
    assert c.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def test_terminate_disarms_in_the_air_and_reports_critical_until_the_next_arming():
    c = make(mode=Px4Mode.OFFBOARD, armed=True, landed=False, setpoint_t=10.0)
    key = c.status_key()
    reply = c.handle(10.0, Terminate("simulation fault"))
    assert not c.armed and c.system_status == mavlink.MAV_STATE_CRITICAL and c.status_key() != key
    assert [t.text for t in reply.texts] == ["Disarmed by simulation fault"]
    assert c.handle(11.0, Tick(True)).texts == () and c.system_status == mavlink.MAV_STATE_CRITICAL
    c.handle(11.0, SP)
    assert c.handle(11.0, Arm()).result == OK and c.system_status == mavlink.MAV_STATE_ACTIVE
