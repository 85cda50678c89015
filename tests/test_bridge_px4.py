"""PX4 custom modes against PX4's published values, and the PX4 HEARTBEAT helpers."""
import os

import pytest

from mavlink_bridge import px4
from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.link import Link
from mavlink_bridge.px4 import Px4Mode

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402  (only its mode interpreter, as an independent reading)

# px4-mavlink.md section 2 (PX4 px4_custom_mode.h)
PUBLISHED = {Px4Mode.OFFBOARD: 393216, Px4Mode.POSCTL: 196608, Px4Mode.AUTO_LOITER: 50593792,
             Px4Mode.AUTO_LAND: 100925440, Px4Mode.AUTO_TAKEOFF: 33816576, Px4Mode.AUTO_RTL: 84148224,
             Px4Mode.AUTO_MISSION: 67371008, Px4Mode.MANUAL: 65536, Px4Mode.STABILIZED: 458752}
PYMAVLINK_NAMES = {Px4Mode.OFFBOARD: "OFFBOARD", Px4Mode.POSCTL: "POSCTL", Px4Mode.AUTO_LOITER: "LOITER",
                   Px4Mode.AUTO_LAND: "LAND", Px4Mode.AUTO_TAKEOFF: "TAKEOFF", Px4Mode.AUTO_RTL: "RTL",
                   Px4Mode.AUTO_MISSION: "MISSION", Px4Mode.MANUAL: "MANUAL", Px4Mode.STABILIZED: "STABILIZED"}


@pytest.mark.parametrize("mode, value", PUBLISHED.items(), ids=lambda x: getattr(x, "label", str(x)))
def test_custom_mode_matches_px4(mode, value):
    assert mode.custom_mode == value
    assert Px4Mode.from_custom_mode(value) is mode
    assert mavutil.interpret_px4_mode(0, value) == PYMAVLINK_NAMES[mode]


def test_do_set_mode_params_give_the_mode():
    assert Px4Mode.from_main_sub(6, 0) is Px4Mode.OFFBOARD
    assert Px4Mode.from_main_sub(4, 3) is Px4Mode.AUTO_LOITER
    with pytest.raises(ValueError):
        Px4Mode.from_main_sub(4, 42)


@pytest.mark.parametrize("mode", list(Px4Mode), ids=lambda m: m.label)
@pytest.mark.parametrize("armed", [False, True])
def test_heartbeat_round_trip(mode, armed):
    (msg,) = Link(245, 190).receive_datagram(Link(1, 1).encode(px4.heartbeat(mode, armed)))
    state = px4.decode_heartbeat(msg)
    assert (state.mode, state.armed) == (mode, armed)
    assert state.system_status == (M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY)
    assert (state.mav_type, state.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert state.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert bool(state.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED) == armed
    assert mavutil.mode_string_v10(msg) == mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)


def test_heartbeat_base_mode_bits_follow_px4():
    assert px4.heartbeat(Px4Mode.AUTO_LOITER, False).base_mode == 1 | 4 | 8 | 16      # AUTO|GUIDED|STABILIZE
    assert px4.heartbeat(Px4Mode.POSCTL, True).base_mode == 1 | 16 | 64 | 128         # MANUAL_INPUT|STABILIZE
    assert px4.heartbeat(Px4Mode.OFFBOARD, True, M.MAV_STATE_CRITICAL).system_status == M.MAV_STATE_CRITICAL


def test_decode_heartbeat_of_a_non_px4_mode():
    msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3)
    state = px4.decode_heartbeat(msg)
    assert state.mode is None and not state.armed
    odd = M.MAVLink_heartbeat_message(2, 12, 1, 0x2A0000, 3, 3)      # custom mode enabled, main mode 42
    assert px4.decode_heartbeat(odd).mode is None
