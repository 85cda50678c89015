"""`sitl-plant` as a real subprocess, checked with pymavlink's mavutil as the independent client (issue 5).

Times are read from the plant's own telemetry stamps (its boot clock) wherever a rate or a delay is checked, so
the assertions do not depend on how busy this machine is.
"""
from __future__ import annotations

import time

import pytest

from plant_harness import (HOLD, LAND, OFFBOARD, M, PlantProcess, command, drain, heartbeat, int_param, int_wire,
                           rates, wait_for)


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """One real-time plant for the tests that leave it disarmed in Hold."""
    with PlantProcess(tmp_path_factory.mktemp("plant")) as p:
        p.c = p.client()
        yield p
        rc, stats, err = p.stop()
        assert rc == 0, err
        assert stats["server"]["handler_errors"] == 0


def stamp_window(c, types, seconds: float, start_type="ATTITUDE"):
    """Messages of `types` received while the plant's clock (ATTITUDE.time_boot_ms) advanced by `seconds`."""
    first = wait_for(c, lambda m: True, start_type, 2.0)
    t_end_ms = first.time_boot_ms + seconds * 1000
    got = []
    while True:
        m = c.recv_match(type=list(types) + [start_type], blocking=True, timeout=3.0)
        assert m is not None, "telemetry stopped"
        if m.get_type() == start_type and m.time_boot_ms >= t_end_ms:
            return got
        if m.get_type() in types:
            got.append(m)


def test_heartbeat_contents_and_rate(plant):
    c = plant.c
    hb = heartbeat(c)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == HOLD and hb.system_status == M.MAV_STATE_STANDBY
    beats = stamp_window(c, ["HEARTBEAT"], 3.0)
    assert 2 <= len(beats) <= 4          # 1 Hz of plant time: 3 in a 3 s window, give or take the window's edges


def test_default_streams_present(plant):
    names = {m.get_type() for m in stamp_window(plant.c, ["HIGHRES_IMU", "ODOMETRY", "ATTITUDE_QUATERNION",
                                                         "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE",
                                                         "ALTITUDE", "GLOBAL_POSITION_INT", "TIMESYNC"], 1.0)}
    assert {"HIGHRES_IMU", "ODOMETRY", "SYS_STATUS", "EXTENDED_SYS_STATE", "ALTITUDE", "TIMESYNC"} <= names


def test_odometry_frames_at_rest(plant):
    odo = wait_for(plant.c, lambda m: True, "ODOMETRY", 2.0)
    assert (odo.frame_id, odo.child_frame_id) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED)
    assert odo.estimator_type == M.MAV_ESTIMATOR_TYPE_AUTOPILOT
    # nose East at start (ENU yaw 0), as PX4 SITL's Gazebo vehicles: NED yaw +90 deg
    assert odo.q == pytest.approx([0.5 ** 0.5, 0.0, 0.0, 0.5 ** 0.5], abs=1e-6)
    variances = {0, 6, 11, 15, 18, 20}
    assert all((v == v) == (i in variances) for i, v in enumerate(odo.pose_covariance))   # NaN except variances
    imu = wait_for(plant.c, lambda m: True, "HIGHRES_IMU", 2.0)
    assert imu.zacc == pytest.approx(-9.81, abs=0.2)                                   # FRD: gravity reaction up
    assert imu.fields_updated & 0x3F == 0x3F


def test_every_command_is_acked(plant):
    c = plant.c
    assert command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    version = wait_for(c, lambda m: True, "AUTOPILOT_VERSION", 2.0)
    assert version.flight_sw_version >> 16 == 0x010D          # PX4 1.13: takes SET_ACTUATOR_CONTROL_TARGET
    assert command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    home = wait_for(c, lambda m: True, "HOME_POSITION", 2.0)
    assert home.latitude == 473977420 and home.altitude == 488000
    assert command(c, M.MAV_CMD_REQUEST_MESSAGE, 99999) == M.MAV_RESULT_FAILED
    for unsupported in (M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_CMD_DO_ORBIT, M.MAV_CMD_PREFLIGHT_CALIBRATION,
                        31337):
        assert command(c, unsupported) == M.MAV_RESULT_UNSUPPORTED
    assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 2) == M.MAV_RESULT_UNSUPPORTED
    # commands for another system are ignored, as newer PX4 does: no ACK at all
    assert command(c, M.MAV_CMD_REQUEST_MESSAGE, 148, target=(7, 1), timeout=0.5) is None


def test_mode_echoed_in_heartbeat(plant):
    c = plant.c
    assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 4, 6) == M.MAV_RESULT_ACCEPTED
    assert heartbeat(c, lambda m: m.custom_mode == LAND) is not None
    assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED   # not in Land
    assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 1, 0) == M.MAV_RESULT_TEMPORARILY_REJECTED     # Manual: no RC
    assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == M.MAV_RESULT_ACCEPTED
    assert heartbeat(c, lambda m: m.custom_mode == HOLD) is not None
    assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    hb = heartbeat(c, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
    assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    assert heartbeat(c, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED) is not None


def test_set_message_interval_changes_rate(plant):
    c = plant.c
    assert command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000) == 0  # 20 Hz
    wait_for(c, lambda m: True, "COMMAND_ACK", 0.1)
    n = len(stamp_window(c, ["LOCAL_POSITION_NED"], 2.0))
    assert n == pytest.approx(40, rel=0.1)
    assert command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0) == 0      # default
    n = len(stamp_window(c, ["LOCAL_POSITION_NED"], 1.0))
    assert n == pytest.approx(30, rel=0.1)                                                            # 30 Hz
    assert command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1) == 0
    assert stamp_window(c, ["LOCAL_POSITION_NED"], 0.5)[3:] == []      # a few may still have been in flight
    assert command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000) == M.MAV_RESULT_FAILED
    assert command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 100_000) == M.MAV_RESULT_FAILED
    assert command(c, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == 0
    assert wait_for(c, lambda m: True, "MESSAGE_INTERVAL", 1.0).interval_us == -1


def test_parameter_protocol(plant):
    c = plant.c
    c.mav.param_request_list_send(1, 1)
    seen = {}
    while True:
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if m is None:
            break
        seen[m.param_index] = m
    count = next(iter(seen.values())).param_count
    assert count > 40 and sorted(seen) == list(range(count))
    names = {m.param_id: m for m in seen.values()}
    assert names["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert int_param(names["COM_OBL_RC_ACT"].param_value) == 4          # Land, byte-wise INT32 as PX4 sends
    assert names["MC_ROLLRATE_P"].param_value == pytest.approx(0.15)
    c.mav.param_set_send(1, 1, b"MPC_LAND_SPEED", 0.9, M.MAV_PARAM_TYPE_REAL32)
    echo = wait_for(c, lambda m: m.param_id == "MPC_LAND_SPEED", "PARAM_VALUE", 2.0)
    assert echo.param_value == pytest.approx(0.9) and echo.param_index == names["MPC_LAND_SPEED"].param_index
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_wire(3), M.MAV_PARAM_TYPE_INT32)       # RTL: not flown
    echo = wait_for(c, lambda m: m.param_id == "COM_OBL_RC_ACT", "PARAM_VALUE", 2.0)
    assert int_param(echo.param_value) == 4                             # refused: the old value comes back
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_wire(5), M.MAV_PARAM_TYPE_INT32)
    assert int_param(wait_for(c, lambda m: m.param_id == "COM_OBL_RC_ACT", "PARAM_VALUE", 2.0).param_value) == 5
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_wire(4), M.MAV_PARAM_TYPE_INT32)
    c.mav.param_request_read_send(1, 1, b"", names["MAV_SYS_ID"].param_index)
    assert int_param(wait_for(c, lambda m: m.param_id == "MAV_SYS_ID", "PARAM_VALUE", 2.0).param_value) == 1


def test_second_client_gets_no_control(plant):
    """The offboard link talks to its configured peer only (pinned, issue 28); a client on another port is ignored
    (no ACK, no mode change)."""
    intruder = __import__("pymavlink.mavutil", fromlist=["x"]).mavlink_connection(
        f"udpout:127.0.0.1:{plant.port}", source_system=200, source_component=190, dialect="common")
    intruder.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    assert intruder.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.7) is None
    assert heartbeat(plant.c).custom_mode == HOLD
    intruder.close()


# --- flights ---------------------------------------------------------------------------------------------------
def stream(c, seconds: float, thrust: float, period: float = 0.02):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        rates(c, thrust)
        time.sleep(period)          # the stream's own pace (50 Hz), not a synchronisation


def test_offboard_arming_rules_and_climb(tmp_path):
    with PlantProcess(tmp_path) as plant:
        c = plant.client()
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED     # disarmed: accepted (PX4)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
        text = wait_for(c, lambda m: "No offboard signal" in m.text, "STATUSTEXT", 2.0)
        assert text is not None and text.text == "Arming denied: No offboard signal"
        stream(c, 0.3, 0.0)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert heartbeat(c, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
                         and m.custom_mode == OFFBOARD) is not None
        z0 = wait_for(c, lambda m: True, "ODOMETRY", 1.0).z
        stream(c, 1.0, 0.85)              # hover 0.75: PX4 SITL output semantics
        drain(c)
        odo = wait_for(c, lambda m: True, "ODOMETRY", 1.0)
        lpn = wait_for(c, lambda m: m.time_boot_ms >= odo.time_usec // 1000, "LOCAL_POSITION_NED", 1.0)
        alt = wait_for(c, lambda m: m.time_usec >= odo.time_usec, "ALTITUDE", 1.0)
        imu = wait_for(c, lambda m: m.time_usec >= odo.time_usec, "HIGHRES_IMU", 1.0)
        stream(c, 0.2, 0.85)
        rc, stats, _ = plant.stop()
    assert odo.z < z0 - 0.3                       # NED: climbing is z decreasing
    assert lpn.z < z0 - 0.3 and lpn.vz < 0        # the same estimate in LOCAL_POSITION_NED
    assert alt.altitude_local == pytest.approx(-lpn.z, abs=0.5) and alt.altitude_local > 0.3
    assert imu.pressure_alt > 488.0 + 0.2         # the barometer, an independent sensor, sees it too
    assert rc == 0 and stats["final_state"]["p_enu_m"][2] > alt.altitude_local   # ENU z up, still climbing


TIMESYNC_MARK_NS = 0x5E7_0000_0001


def plant_time_ms_of_last_setpoint(c, hover_ned) -> float:
    """Send one position setpoint and a TIMESYNC request in one datagram; the plant handles a datagram's frames
    at one plant time, and answers the request with it (tc1 [ns]): the plant time [ms] of that setpoint."""
    frames = [c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, *hover_ned, 0, 0,
                                                         0, 0, 0, 0, 0, 0),
              c.mav.timesync_encode(0, TIMESYNC_MARK_NS)]
    data = b""
    for msg in frames:
        data += msg.pack(c.mav)
        c.mav.seq = (c.mav.seq + 1) % 256
    c.write(data)
    reply = wait_for(c, lambda m: m.ts1 == TIMESYNC_MARK_NS and m.tc1 != 0, "TIMESYNC", 2.0)
    assert reply is not None, "no TIMESYNC answer"
    return reply.tc1 * 1e-6


@pytest.mark.timing
def test_setpoint_stream_stopped_failsafe_lands_and_disarms(tmp_path):
    with PlantProcess(tmp_path) as plant:
        c = plant.client()
        hover = [0.0, 0.0, -1.0]          # NED: 1 m up
        for _ in range(10):
            c.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, *hover, 0, 0, 0,
                                                     0, 0, 0, 0, 0)
            time.sleep(0.02)
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        t_min, t_end = time.monotonic() + 3.0, time.monotonic() + 30.0
        z_ned = 0.0
        while time.monotonic() < t_min or (abs(z_ned - hover[2]) > 0.2 and time.monotonic() < t_end):
            c.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, *hover, 0, 0, 0,
                                                     0, 0, 0, 0, 0)    # fly to 1 m and hold (a busy plant's
            time.sleep(0.02)                                           # clock runs slow: until it is there)
            while (odo := c.recv_match(type="ODOMETRY", blocking=False)) is not None:
                z_ned = odo.z
        # The failsafe runs on the plant's clock, so both ends are measured in plant time, not by when this
        # process got round to reading (under load that was hundreds of ms late, and the interval 700-860 ms):
        # the last setpoint shares a datagram with a TIMESYNC, answered with the plant time it was handled at.
        last_sp = plant_time_ms_of_last_setpoint(c, hover)
        assert wait_for(c, lambda m: True, "ODOMETRY", 1.0).z == pytest.approx(-1.0, abs=0.3)
        hb = heartbeat(c, lambda m: m.custom_mode != OFFBOARD, timeout=3.0)
        after = wait_for(c, lambda m: True, "ATTITUDE", 1.0).time_boot_ms    # the next one sent: plant time
        assert hb.custom_mode == LAND and hb.system_status == M.MAV_STATE_CRITICAL
        assert 900 <= after - last_sp <= 1200                     # COM_OF_LOSS_T = 1 s, within 0.2 s
        texts = []
        disarmed = None
        t_end = time.monotonic() + 15.0
        while disarmed is None and time.monotonic() < t_end:
            m = c.recv_match(type=["HEARTBEAT", "STATUSTEXT"], blocking=True, timeout=1.0)
            if m is not None and m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            elif m is not None and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                disarmed = m
        rc, stats, _ = plant.stop()
    assert disarmed is not None and disarmed.system_status == M.MAV_STATE_STANDBY
    assert "Landing detected" in texts and "Disarmed by landing" in texts
    assert stats["final_state"]["p_enu_m"][2] == 0.0


def test_invalid_setpoints_are_refused_and_no_proof_of_life(tmp_path):
    with PlantProcess(tmp_path) as plant:
        c = plant.client()
        for _ in range(20):
            rates(c, float("nan"))
            c.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 1.5)
            c.mav.set_attitude_target_send(0, 1, 1, 128 | 1, [1, 0, 0, 0], 0, 0, 0, 0.5)     # roll rate ignored
            c.mav.set_attitude_target_send(0, 7, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5)         # not for us
        text = wait_for(c, lambda m: m.text.startswith("Offboard:"), "STATUSTEXT", 2.0)
        assert text is not None
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
        rc, stats, _ = plant.stop()
    assert stats["server"]["setpoints_refused"] == 60 and stats["server"]["setpoints_accepted"] == 0
    assert stats["server"]["wrong_target"] == 20


def test_actuator_control_target_flies(tmp_path):
    """PX4 v1.13 group 0: normalised roll, pitch, yaw (FRD signs) and thrust, mixed by the plant."""
    with PlantProcess(tmp_path) as plant:
        c = plant.client()
        for _ in range(5):
            c.mav.set_actuator_control_target_send(0, 0, 1, 1, [0, 0, 0, 0.0, 0, 0, 0, 0])
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            c.mav.set_actuator_control_target_send(0, 0, 1, 1, [0, 0, 0, 0.85, 0, 0, 0, 0])
            time.sleep(0.02)
        drain(c)
        odo = wait_for(c, lambda m: True, "ODOMETRY", 1.0)
        plant.stop()
    assert odo.z < -0.3 and abs(odo.rollspeed) < 0.05 and abs(odo.pitchspeed) < 0.05


def test_gcs_link_takeoff_land_and_other_command_forms(tmp_path):
    """The ground-station link (18570 -> 14550 role) next to the offboard one: NAV_TAKEOFF / NAV_LAND flown by the
    plant's own modes, COMMAND_INT, SET_MODE and TIMESYNC answered."""
    with PlantProcess(tmp_path, gcs=True) as plant:
        gcs = plant.client(port=plant.gcs_remote_port, sysid=255)
        app = plant.client()
        gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.0, M.MAV_PARAM_TYPE_REAL32)
        assert wait_for(gcs, lambda m: m.param_id == "MIS_TAKEOFF_ALT", "PARAM_VALUE", 2.0).param_value == 1.0
        gcs.mav.timesync_send(0, 123456789)
        sync = wait_for(gcs, lambda m: m.tc1 != 0, "TIMESYNC", 2.0)
        assert sync.ts1 == 123456789 and sync.tc1 > 0
        gcs.mav.command_int_send(1, 1, 0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, float("nan"))
        assert wait_for(gcs, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF, "COMMAND_ACK", 2.0).result == 0
        assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert wait_for(app, lambda m: m.text == "Armed by external command", "STATUSTEXT", 2.0)   # both links
        hold = heartbeat(gcs, lambda m: m.custom_mode == HOLD, timeout=6.0)          # takeoff done -> Hold
        assert hold is not None and hold.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        drain(gcs)
        assert wait_for(gcs, lambda m: True, "LOCAL_POSITION_NED", 1.0).z == pytest.approx(-1.0, abs=0.15)
        gcs.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (6 << 24) | (4 << 16))        # SET_MODE: Land
        assert wait_for(gcs, lambda m: m.command == M.MAV_CMD_DO_SET_MODE, "COMMAND_ACK", 2.0).result == 0
        assert heartbeat(gcs, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=8.0) is not None
        plant.stop()
