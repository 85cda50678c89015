"""The uORB topics a flight's ULog holds: PX4's names, field names, types and frames (PX4 v1.14 `msg/*.msg`).

Each format is a subset of PX4's message, in PX4's field order, so that PX4's tools find every field by the name
they expect (Flight Review, PlotJuggler and pyulog look fields up by name, not by position). Frames as uORB has
them: world NED [m], body FRD, quaternions (w, x, y, z) rotating FRD into NED. docs/ulog.md has the mapping to
the recording's entities.
"""
from __future__ import annotations

from mavlink_bridge.px4 import Px4Mode
from offboard.logs.ulog.writer import Topic

T = ("uint64_t", "timestamp", 0)
T_SAMPLE = ("uint64_t", "timestamp_sample", 0)


def _f(*names: str) -> tuple[tuple[str, str, int], ...]:
    return tuple(("float", name, 0) for name in names)


def _v(name: str, n: int, kind: str = "float") -> tuple[str, str, int]:
    return (kind, name, n)


_LOCAL_POSITION = (T, T_SAMPLE, ("bool", "xy_valid", 0), ("bool", "z_valid", 0), ("bool", "v_xy_valid", 0),
                   ("bool", "v_z_valid", 0), *_f("x", "y", "z", "vx", "vy", "vz", "z_deriv", "ax", "ay", "az",
                                                 "heading"))
_ATTITUDE = (T, T_SAMPLE, _v("q", 4))
_ANGULAR_VELOCITY = (T, T_SAMPLE, _v("xyz", 3), _v("xyz_derivative", 3))

VEHICLE_LOCAL_POSITION = Topic("vehicle_local_position", _LOCAL_POSITION)
VEHICLE_ATTITUDE = Topic("vehicle_attitude", _ATTITUDE)
VEHICLE_ANGULAR_VELOCITY = Topic("vehicle_angular_velocity", _ANGULAR_VELOCITY)
# PX4 SITL publishes the simulator's truth under these names, with the estimate's formats.
VEHICLE_LOCAL_POSITION_GROUNDTRUTH = Topic("vehicle_local_position_groundtruth", _LOCAL_POSITION)
VEHICLE_ATTITUDE_GROUNDTRUTH = Topic("vehicle_attitude_groundtruth", _ATTITUDE)
VEHICLE_ANGULAR_VELOCITY_GROUNDTRUTH = Topic("vehicle_angular_velocity_groundtruth", _ANGULAR_VELOCITY)

# The reference: what PX4's offboard mode takes (trajectory_setpoint) and what its position controller logs.
TRAJECTORY_SETPOINT = Topic("trajectory_setpoint", (T, _v("position", 3), _v("velocity", 3),
                                                    _v("acceleration", 3), _v("jerk", 3), *_f("yaw", "yawspeed")))
VEHICLE_LOCAL_POSITION_SETPOINT = Topic("vehicle_local_position_setpoint", (
    T, *_f("x", "y", "z", "vx", "vy", "vz"), _v("acceleration", 3), _v("thrust", 3), *_f("yaw", "yawspeed")))
VEHICLE_ATTITUDE_SETPOINT = Topic("vehicle_attitude_setpoint", (T, *_f("roll_body", "pitch_body", "yaw_body"),
                                                                _v("q_d", 4), _v("thrust_body", 3)))
VEHICLE_RATES_SETPOINT = Topic("vehicle_rates_setpoint", (T, *_f("roll", "pitch", "yaw"), _v("thrust_body", 3)))
VEHICLE_THRUST_SETPOINT = Topic("vehicle_thrust_setpoint", (T, T_SAMPLE, _v("xyz", 3)))
VEHICLE_TORQUE_SETPOINT = Topic("vehicle_torque_setpoint", (T, T_SAMPLE, _v("xyz", 3)))
ACTUATOR_MOTORS = Topic("actuator_motors", (T, T_SAMPLE, _v("control", 12), ("uint16_t", "reversible_flags", 0)))
SENSOR_COMBINED = Topic("sensor_combined", (T, _v("gyro_rad", 3), ("uint32_t", "gyro_integral_dt", 0),
                                            ("int32_t", "accelerometer_timestamp_relative", 0),
                                            _v("accelerometer_m_s2", 3), ("uint32_t", "accelerometer_integral_dt", 0)))
VEHICLE_STATUS = Topic("vehicle_status", (T, ("uint8_t", "arming_state", 0), ("uint8_t", "nav_state", 0),
                                          ("uint8_t", "vehicle_type", 0), ("uint8_t", "system_type", 0),
                                          ("uint8_t", "system_id", 0), ("uint8_t", "component_id", 0)))

# The plant's simulated battery (its part of the recording, plant/battery): PX4 v1.14 battery_status's fields for
# what the plant simulates, in PX4's order (remaining in [0, 1], discharged_mah [mAh]).
BATTERY_STATUS = Topic("battery_status", (T, ("bool", "connected", 0), *_f("voltage_v", "current_a"),
                                          *_f("discharged_mah", "remaining")))

# vehicle_status.arming_state (PX4 v1.14) and vehicle_status.nav_state of each PX4 mode (uORB's NAVIGATION_STATE_*).
ARMING_STATE_DISARMED, ARMING_STATE_ARMED = 1, 2
NAV_STATE = {Px4Mode.MANUAL: 0, Px4Mode.ALTCTL: 1, Px4Mode.POSCTL: 2, Px4Mode.AUTO_MISSION: 3,
             Px4Mode.AUTO_LOITER: 4, Px4Mode.AUTO_RTL: 5, Px4Mode.ACRO: 10, Px4Mode.OFFBOARD: 14,
             Px4Mode.STABILIZED: 15, Px4Mode.AUTO_TAKEOFF: 17, Px4Mode.AUTO_LAND: 18, Px4Mode.AUTO_PRECLAND: 20,
             Px4Mode.AUTO_READY: 4}
NAV_STATE_BY_LABEL = {mode.label: state for mode, state in NAV_STATE.items()}
MODE_BY_NAV_STATE = {state: mode.label for mode, state in NAV_STATE.items() if mode is not Px4Mode.AUTO_READY}
VEHICLE_TYPE_ROTARY_WING, MAV_TYPE_QUADROTOR = 1, 2

# Every topic a flight's ULog holds, in the order written.
FLIGHT_TOPICS = (VEHICLE_LOCAL_POSITION, VEHICLE_ATTITUDE, VEHICLE_ANGULAR_VELOCITY, SENSOR_COMBINED,
                 TRAJECTORY_SETPOINT, VEHICLE_LOCAL_POSITION_SETPOINT, VEHICLE_ATTITUDE_SETPOINT,
                 VEHICLE_RATES_SETPOINT, VEHICLE_THRUST_SETPOINT, VEHICLE_TORQUE_SETPOINT, ACTUATOR_MOTORS,
                 VEHICLE_STATUS, BATTERY_STATUS, VEHICLE_LOCAL_POSITION_GROUNDTRUTH, VEHICLE_ATTITUDE_GROUNDTRUTH,
                 VEHICLE_ANGULAR_VELOCITY_GROUNDTRUTH)
