"""The plant server's pure parts without sockets: stream scheduler, setpoint decoding, sensors, impairments,
parameters, flight tasks, land detector, on-board controller, telemetry builders."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from mavlink_bridge import frames
from mavlink_bridge.px4 import Px4Mode
from sitl_plant import setpoints, telemetry
from sitl_plant.commander import Commander, SetpointKind
from sitl_plant.config import Home
from sitl_plant.flight_tasks import FlightTasks
from sitl_plant.impairments import Impairer, LinkImpairments
from sitl_plant.land_detector import LandDetector
from sitl_plant.model import Plant, hover_state
from sitl_plant.onboard import ATTITUDE, IDLE, POSITION, RATES, SP_P, SP_Q, SP_RATES, SP_THRUST, SP_YAW, \
    OnboardController, empty_setpoint
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.params_protocol import INT32, PARAM_SPECS, ParamStore, decode_value, encode_value
from sitl_plant.vehicle.px4_control import AttitudeGains, PositionGains, RateGains, hover_thrust_normalised
from sitl_plant.vehicle.rotations import quat_from_euler
from sitl_plant.sensors import FIELDS_BARO, FIELDS_MAG, ImuNoise, Sensors

OS4 = load_vehicle("os4")


# --- stream scheduler ------------------------------------------------------------------------------------------
def count_due(s: telemetry.StreamScheduler, msgid: int, t0: float, t1: float, dt: float = 0.004) -> int:
    return sum(msgid in s.due(t) for t in np.arange(t0, t1, dt))


def test_scheduler_rates_and_intervals():
    s = telemetry.StreamScheduler(telemetry.ONBOARD_RATES_HZ)
    assert count_due(s, M.MAVLINK_MSG_ID_ODOMETRY, 0.0, 10.0) == pytest.approx(300, abs=1)
    assert s.set_interval(M.MAVLINK_MSG_ID_ODOMETRY, 4000, 10.0) == M.MAV_RESULT_ACCEPTED
    assert count_due(s, M.MAVLINK_MSG_ID_ODOMETRY, 10.0, 12.0) == pytest.approx(500, abs=1)
    assert s.set_interval(M.MAVLINK_MSG_ID_ODOMETRY, -1, 12.0) == M.MAV_RESULT_ACCEPTED
    assert count_due(s, M.MAVLINK_MSG_ID_ODOMETRY, 12.0, 13.0) == 0 and s.interval_us(M.MAVLINK_MSG_ID_ODOMETRY) == -1
    assert s.set_interval(M.MAVLINK_MSG_ID_ODOMETRY, 0, 13.0) == M.MAV_RESULT_ACCEPTED
    assert s.interval_us(M.MAVLINK_MSG_ID_ODOMETRY) == 33333
    assert s.set_interval(M.MAVLINK_MSG_ID_HEARTBEAT, 10_000, 0.0) == M.MAV_RESULT_FAILED
    assert s.set_interval(M.MAVLINK_MSG_ID_RC_CHANNELS, 10_000, 0.0) == M.MAV_RESULT_FAILED   # cannot build it
    assert s.set_interval(M.MAVLINK_MSG_ID_ODOMETRY, -7, 0.0) == M.MAV_RESULT_DENIED
    # an interval MESSAGE_INTERVAL (int32 [us]) could not report is refused, not kept to overflow the answer
    before = s.interval_us(M.MAVLINK_MSG_ID_ODOMETRY)
    assert s.set_interval(M.MAVLINK_MSG_ID_ODOMETRY, 1e38, 0.0) == M.MAV_RESULT_DENIED
    assert s.interval_us(M.MAVLINK_MSG_ID_ODOMETRY) == before


def test_scheduler_does_not_burst_after_a_stall():
    s = telemetry.StreamScheduler({M.MAVLINK_MSG_ID_ATTITUDE: 100.0})
    s.due(0.0)
    assert s.due(5.0) == [M.MAVLINK_MSG_ID_ATTITUDE] and s.due(5.004) == []


# --- setpoints -------------------------------------------------------------------------------------------------
def att(type_mask, q=(1, 0, 0, 0), rates=(0.0, 0.0, 0.0), thrust=0.5, t_ms=7):
    return M.MAVLink_set_attitude_target_message(t_ms, 1, 1, type_mask, list(q), *rates, thrust)


def test_body_rates_setpoint_frd_to_flu():
    sp = setpoints.attitude_target(att(128, rates=(0.1, 0.2, 0.3)))
    assert sp.kind is SetpointKind.BODY_RATE and sp.control_mode == RATES and sp.echo_time_s == 0.007
    assert sp.values[SP_RATES] == pytest.approx([0.1, -0.2, -0.3]) and sp.values[SP_THRUST] == 0.5
    assert setpoints.attitude_target(att(128 | 4, rates=(0.1, 0.2, 9.0))).values[SP_RATES][2] == 0.0


@pytest.mark.parametrize("msg", [att(128, thrust=math.nan), att(128, thrust=1.2), att(128, thrust=-0.1),
                                 att(129), att(130), att(128, rates=(25.0, 0, 0)), att(128, rates=(math.inf, 0, 0)),
                                 att(7, q=(0, 0, 0, 0)), att(7, q=(math.nan, 0, 0, 1)), att(7 | 64), att(7 | 32)])
def test_bad_attitude_setpoints_refused(msg):
    assert isinstance(setpoints.attitude_target(msg), setpoints.Refusal)


def test_attitude_setpoint_is_normalised_and_converted():
    q_ned = np.array([math.cos(0.25), 0.0, 0.0, math.sin(0.25)]) * 1.2     # yaw 0.5 rad NED, not unit
    sp = setpoints.attitude_target(att(7, q=q_ned))
    assert sp.control_mode == ATTITUDE
    assert sp.values[SP_Q] == pytest.approx(frames.quat_ned_frd_to_enu_flu(q_ned / 1.2))


def pos(mask, xyz=(1.0, 2.0, -3.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), yaw=0.0, frame=M.MAV_FRAME_LOCAL_NED):
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *xyz, *v, *a, yaw, 0.0)


def test_position_setpoint_ned_to_enu_and_nan_for_ignored():
    sp = setpoints.position_target(pos(0x9F8), np.array([1.0, 0, 0, 0]))
    assert sp.values[SP_P] == pytest.approx([2.0, 1.0, 3.0])
    assert np.all(np.isnan(sp.values[3:9]))                 # velocity and acceleration not set
    assert sp.values[SP_YAW] == pytest.approx(math.pi / 2)  # yaw 0 NED (north) = pi/2 ENU
    vel = setpoints.position_target(pos(0x9C7, v=(1.0, 0.0, -0.5)), np.array([1.0, 0, 0, 0]))
    assert np.all(np.isnan(vel.values[SP_P])) and vel.values[3:6] == pytest.approx([0.0, 1.0, 0.5])


def test_body_ned_velocity_turns_with_yaw_only():
    q_enu = quat_from_euler(0.0, 0.0, 0.0)                  # nose East = NED yaw 90 deg
    sp = setpoints.position_target(pos(0x9C7, v=(1.0, 0.0, 0.0), frame=M.MAV_FRAME_BODY_NED), q_enu)
    assert sp.values[3:6] == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)      # forward = East


@pytest.mark.parametrize("msg", [pos(0x9F8, xyz=(math.nan, 0, 0)), pos(0x9F8 | 0x200), pos(0xFFF),
                                 pos(0x9F8, frame=M.MAV_FRAME_GLOBAL_INT), pos(0x9C7, v=(500.0, 0, 0))])
def test_bad_position_setpoints_refused(msg):
    assert isinstance(setpoints.position_target(msg, np.array([1.0, 0, 0, 0])), setpoints.Refusal)


def test_actuator_setpoint_group_0_only_frd_signs():
    msg = M.MAVLink_set_actuator_control_target_message(5, 0, 1, 1, [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0])
    sp = setpoints.actuator_target(msg)
    assert sp.kind is SetpointKind.ACTUATOR and sp.values[19:23] == pytest.approx([0.1, -0.2, -0.3, 0.4])
    msg.group_mlx = 1
    assert isinstance(setpoints.actuator_target(msg), setpoints.Refusal)
    assert isinstance(setpoints.actuator_target(M.MAVLink_set_actuator_control_target_message(
        5, 0, 1, 1, [0, 0, 0, 1.5, 0, 0, 0, 0])), setpoints.Refusal)


# --- sensors ---------------------------------------------------------------------------------------------------
def test_sensors_seeded_and_sampled_at_their_rates():
    a, b = Sensors(ImuNoise(), seed=1), Sensors(ImuNoise(), seed=1)
    f, w, q = np.array([0.0, 0.0, 9.81]), np.zeros(3), np.array([1.0, 0, 0, 0])
    fields = []
    for k in range(25):
        sa, sb = a.sample(k * 0.004, f, w, q, 488.0), b.sample(k * 0.004, f, w, q, 488.0)
        assert np.array_equal(sa.vectors_flu, sb.vectors_flu)
        fields.append(sa.fields_updated)
    assert sum(bool(x & FIELDS_MAG) for x in fields) == 9       # 100 Hz out of 250 Hz samples (t = 0 .. 0.096)
    assert sum(bool(x & FIELDS_BARO) for x in fields) == 5      # 50 Hz
    quiet = Sensors(ImuNoise(0.0, 0.0, gyro_bias_rad_s=(0.01, 0.0, 0.0), mag_noise_gauss=0, baro_noise_pa=0), 2)
    s = quiet.sample(0.0, f, w, q, 0.0)
    assert s.accel_flu_m_s2 == pytest.approx(f) and s.gyro_flu_rad_s == pytest.approx([0.01, 0, 0])
    assert s.abs_pressure_hpa == pytest.approx(1013.25) and s.pressure_alt_m == pytest.approx(0.0, abs=1e-6)


# --- impairments -----------------------------------------------------------------------------------------------
def test_impairments_drop_duplicate_delay_reorder():
    imp = Impairer(LinkImpairments(drop_probability=0.3, duplicate_probability=0.2, reorder_probability=0.1,
                                   delay_s=0.01), seed=4)
    out = [imp.process(1.0, b"x") for _ in range(2000)]
    assert sum(len(o) == 0 for o in out) == imp.dropped and 500 < imp.dropped < 700
    assert sum(len(o) == 2 for o in out) == imp.duplicated > 200
    assert all(at >= 1.01 for o in out for at, _ in o) and imp.reordered > 100
    assert Impairer(LinkImpairments(), 0).process(2.0, b"y") == [(2.0, b"y")]


# --- parameters ------------------------------------------------------------------------------------------------
def test_int_params_bytewise_and_ranges():
    spec = PARAM_SPECS["COM_OBL_RC_ACT"]
    assert spec.kind == INT32 and decode_value(spec, encode_value(spec, 5)) == 5.0
    assert encode_value(spec, 4) != 4.0                                    # byte-wise, not a numeric cast
    store = ParamStore()
    assert store.set("COM_OBL_RC_ACT", 2) is not None and store.set("COM_OBL_RC_ACT", 7) is None
    assert store.set("MPC_THR_MIN", 0.9) is None and "min < max" in store.set("MPC_THR_MAX", 0.5)
    assert "read-only" in store.set("MAV_SYS_ID", 2)
    name, refusal = store.handle_set("NOSUCH", 1.0, M.MAV_PARAM_TYPE_REAL32)
    assert name is None and "unknown" in refusal


# --- flight tasks and land detector ----------------------------------------------------------------------------
def test_land_speed_profile():
    tasks = FlightTasks(0.7, 1.5, 10.0, 5.0, 1.5, 2.5)
    assert [tasks.land_speed(h) for h in (1.0, 5.0, 7.5, 10.0, 50.0)] == pytest.approx([0.7, 0.7, 1.1, 1.5, 1.5])


def test_hold_keeps_entry_point_and_idles_on_ground():
    tasks = FlightTasks(0.7, 1.5, 10.0, 5.0, 1.5, 2.5)
    x = hover_state(OS4, position_enu=(1.0, 2.0, 3.0))[0]
    mode, sp, _ = tasks.setpoint(Px4Mode.AUTO_LOITER, x, landed=False)
    x[0] = 5.0
    mode, sp, _ = tasks.setpoint(Px4Mode.AUTO_LOITER, x, landed=False)
    assert mode == POSITION and sp[SP_P] == pytest.approx([1.0, 2.0, 3.0])
    assert tasks.setpoint(Px4Mode.AUTO_LOITER, x, landed=True)[0] == IDLE
    mode, sp, _ = tasks.setpoint(Px4Mode.AUTO_LAND, x, landed=False)
    assert math.isnan(sp[2]) and sp[5] == pytest.approx(-0.7)


def test_land_detector_hysteresis():
    d = LandDetector()
    assert d.update(0.0, False) is False
    assert d.update(0.1, True) is False and d.update(0.39, True) is False and d.update(0.4, True) is True


# --- on-board controller ---------------------------------------------------------------------------------------
def onboard():
    return OnboardController(OS4, PositionGains(), AttitudeGains(), RateGains(), hover_thrust_normalised(OS4))


def test_position_mode_flies_to_the_setpoint():
    plant, oc = Plant(OS4, x0=hover_state(OS4, position_enu=(0.0, 0.0, 1.0))), onboard()
    sp = empty_setpoint()
    sp[SP_P] = (1.0, -1.0, 2.0)
    sp[SP_YAW] = 0.3
    for _ in range(2500):                                   # 10 s at 250 Hz
        plant.step(oc.update(POSITION, sp, plant.x[0], False, 0.004), 4)
    assert plant.x[0, 0:3] == pytest.approx([1.0, -1.0, 2.0], abs=0.02)


def test_rates_mode_hover_thrust_holds_and_idle_stops():
    plant, oc = Plant(OS4, x0=hover_state(OS4, position_enu=(0.0, 0.0, 5.0))), onboard()
    sp = empty_setpoint()
    sp[SP_RATES] = 0.0
    sp[SP_THRUST] = hover_thrust_normalised(OS4)
    for _ in range(250):
        plant.step(oc.update(RATES, sp, plant.x[0], False, 0.004), 4)
    assert abs(plant.x[0, 5]) < 1e-3 and np.all(np.abs(plant.x[0, 10:13]) < 1e-6)
    assert np.all(oc.update(IDLE, sp, plant.x[0], False, 0.004) == 0.0)


# --- telemetry builders ----------------------------------------------------------------------------------------
def snapshot(x):
    return telemetry.Snapshot(1.234567, x, Commander(), Home(), lambda: None, np.array([1.0, 0, 0, 0, 0.5]),
                              lambda: 3, 0)


def test_odometry_and_attitude_from_a_tilted_moving_state():
    x = hover_state(OS4, position_enu=(1.0, 2.0, 3.0), velocity_enu=(0.1, 0.2, 0.3))[0]
    x[6:10] = quat_from_euler(0.1, 0.0, 0.0)                # roll right wing down about ENU x (east)
    x[10:13] = (0.01, 0.02, 0.03)
    s = snapshot(x)
    odo = telemetry.odometry(s)
    assert (odo.x, odo.y, odo.z) == pytest.approx((2.0, 1.0, -3.0)) and odo.time_usec == 1234567
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx((0.2, 0.1, -0.3))
    assert (odo.rollspeed, odo.pitchspeed, odo.yawspeed) == pytest.approx((0.01, -0.02, -0.03))
    a = telemetry.attitude(s)
    # nose East, FLU roll +0.1 about the forward axis is FRD roll +0.1 too; NED yaw of East is +pi/2
    assert (a.roll, a.pitch, a.yaw) == pytest.approx((0.1, 0.0, math.pi / 2), abs=1e-9) and a.time_boot_ms == 1234


def test_global_position_projection_and_altitude():
    x = hover_state(OS4, position_enu=(100.0, 1000.0, 10.0))[0]            # 1 km north, 100 m east, 10 m up
    s = snapshot(x)
    lat, lon, alt = telemetry.global_position(s)
    assert lat - Home().lat_deg == pytest.approx(1000.0 / 6371000.0 * 180 / math.pi, rel=1e-4)
    assert alt == pytest.approx(498.0)
    assert telemetry.altitude(s).altitude_local == pytest.approx(10.0)
    assert telemetry.sys_status(s).errors_comm == 3
