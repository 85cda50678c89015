"""Telemetry: the stream scheduler of one link and the messages PX4 streams, built from the plant's state (pure).

`StreamScheduler` keeps each stream's period in simulated time (PX4 `Mavlink::configure_streams_to_default`
rates for the onboard link, px4-mavlink.md section 5; the GCS link runs PX4's "Normal" rates with the SITL
boosts of px4-rc.mavlink). SET_MESSAGE_INTERVAL changes a period: -1 disables, 0 restores the default,
HEARTBEAT and messages the plant cannot build are refused (MAV_RESULT_FAILED, as PX4's mavlink module).

`Snapshot` is the vehicle state in MAVLink's frames (NED / FRD) at one instant, converted once by
`mavlink_bridge.frames`; the builders turn it into messages. Times are the plant's boot time (simulated time):
`time_usec` [us], `time_boot_ms` [ms]. No builder raises on a non-finite or absurd state: float fields carry NaN /
inf as they are, integer fields are clamped to their type's range and NaN becomes the field's "unknown" value
(`_int`), so a broken simulation is reported, not crashed on (the server resets such a state at once).
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from mavlink_bridge import frames, messages
from mavlink_bridge.codec import mavlink
from mavlink_bridge.px4 import Px4Mode
from sitl_plant.battery import NO_BATTERY, BatteryState
from sitl_plant.config import Home
from sitl_plant.sensors import ImuSample
from sitl_plant.vehicle.rotations import euler_from_quat

M = mavlink
HEARTBEAT, ODOMETRY, HIGHRES_IMU = M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLINK_MSG_ID_HIGHRES_IMU
MISSION_CURRENT = M.MAVLINK_MSG_ID_MISSION_CURRENT
NO_MISSION = (0, 0, M.MISSION_STATE_NO_MISSION)
INT32_MAX = 2 ** 31 - 1

# Onboard-mode default rates [Hz] (mavlink_main.cpp configure_streams_to_default, MAVLINK_MODE_ONBOARD).
ONBOARD_RATES_HZ = {
    HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_TIMESYNC: 10.0, HIGHRES_IMU: 50.0, M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, ODOMETRY: 30.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0, M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    # GPS_RAW_INT is "unlimited" (every new fix): PX4 SITL's simulated GPS (SensorGpsSim) updates at 8 Hz.
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0, M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0, MISSION_CURRENT: 1.0,
}
# Normal-mode rates with the SITL boosts (px4-rc.mavlink raises ATTITUDE and LOCAL_POSITION_NED to 50 Hz).
GCS_RATES_HZ = {
    HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 50.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0, M.MAVLINK_MSG_ID_ALTITUDE: 1.0, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0, M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 1.0, MISSION_CURRENT: 1.0,
}
# ACTUATOR_OUTPUT_STATUS is in neither default set (PX4 streams it only on request); SET_MESSAGE_INTERVAL or
# REQUEST_MESSAGE gets it on either link.

# Variances of the (ideal) estimate in ODOMETRY: small but honest about being an estimate.
POSITION_VARIANCE_M2 = 1e-4
ORIENTATION_VARIANCE_RAD2 = 1e-6
VELOCITY_VARIANCE_M2_S2 = 1e-4
# Earth radius for the local tangent-plane projection of GLOBAL_POSITION_INT (PX4 map_projection CONSTANTS_RADIUS).
EARTH_RADIUS_M = 6371000.0
PX4_VERSION = (1, 13, 3)          # reported in AUTOPILOT_VERSION: the last PX4 that takes SET_ACTUATOR_CONTROL_TARGET
# What PX4 SITL announces (Mavlink::send_autopilot_capabilities) less what the plant does not do: no
# FLIGHT_TERMINATION (MAV_CMD_DO_FLIGHTTERMINATION is UNSUPPORTED here). MISSION_FLOAT / MISSION_INT: both item
# forms (sitl_plant.missions), flown by sitl_plant.navigator; MISSION_FENCE / MISSION_RALLY: the lists are stored
# and returned (not enforced, as docs/sitl-plant.md says); FTP: the protocol is answered (every file is missing,
# so a ground station falls back at once); SET_ACTUATOR_TARGET: SET_ACTUATOR_CONTROL_TARGET group 0 is flown.
# Bit 1024, SET_ACTUATOR_TARGET in PX4's MAVLink headers, is RESERVED3 in pymavlink's common.xml (withdrawn from
# the standard); PX4 still sets it.
CAPABILITY_SET_ACTUATOR_TARGET = 1024
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_FTP
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | CAPABILITY_SET_ACTUATOR_TARGET | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)


class StreamScheduler:
    """Periods in simulated time of one link's streams; `due(t)` lists the streams to send now."""

    def __init__(self, defaults_hz: dict[int, float]) -> None:
        self.defaults_hz = dict(defaults_hz)
        self.period_s: dict[int, float] = {m: 1.0 / r for m, r in defaults_hz.items() if r > 0}
        self._next: dict[int, float] = {m: 0.0 for m in self.period_s}

    def set_interval(self, msgid: int, interval_us: float, t: float) -> int:
        """SET_MESSAGE_INTERVAL at time t [s]; returns the MAV_RESULT."""
        if msgid == HEARTBEAT or msgid not in BUILDERS or not math.isfinite(interval_us):
            return M.MAV_RESULT_FAILED
        if interval_us == -1:
            self.period_s.pop(msgid, None)
            self._next.pop(msgid, None)
            return M.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            rate = self.defaults_hz.get(msgid, 0.0)
            if rate <= 0:
                self.period_s.pop(msgid, None)
                return M.MAV_RESULT_ACCEPTED
            period = 1.0 / rate
        elif interval_us > INT32_MAX:
            return M.MAV_RESULT_DENIED   # MESSAGE_INTERVAL.interval_us (int32) could not say it (PX4 wraps it)
        elif interval_us > 0:
            period = interval_us * 1e-6
        else:
            return M.MAV_RESULT_DENIED
        self.period_s[msgid] = period
        self._next[msgid] = t
        return M.MAV_RESULT_ACCEPTED

    def interval_us(self, msgid: int) -> int:
        """MESSAGE_INTERVAL's interval_us: -1 disabled, else the period [us]."""
        period = self.period_s.get(msgid)
        return -1 if period is None else round(period * 1e6)

    def due(self, t: float) -> list[int]:
        out = []
        nxt = self._next
        for msgid, period in self.period_s.items():
            when = nxt[msgid]
            if t + 1e-9 >= when:
                out.append(msgid)
                when += period
                nxt[msgid] = when if when > t else t + period    # after a stall: no burst of catch-up sends
        return out


# The default of `Snapshot.outputs`: every motor off, read-only, so that no snapshot can change another's.
MOTORS_OFF = np.zeros(4)
MOTORS_OFF.flags.writeable = False


class Snapshot:
    """The vehicle at one instant in MAVLink frames (converted by mavlink_bridge.frames), built once per send:
    p_ned [m], v_ned [m/s], q_ned_frd, rates_frd [rad/s] as tuples of floats.
    `commander` is read as it is when a builder runs; the IMU is sampled on demand (its noise generator advances
    only when HIGHRES_IMU is sent)."""

    __slots__ = ("t_s", "time_usec", "time_boot_ms", "p_ned", "v_ned", "q_ned_frd", "rates_frd", "commander", "home",
                 "imu", "_attitude_sp", "errors_comm", "load_permille", "battery", "outputs", "mission")

    def __init__(self, t_s: float, x: np.ndarray, commander, home: Home, imu: Callable[[], ImuSample],
                 attitude_sp_enu_flu: np.ndarray, errors_comm: Callable[[], int], load_permille: int,
                 battery: BatteryState = NO_BATTERY, outputs: np.ndarray = MOTORS_OFF,
                 mission: tuple[int, int, int] = NO_MISSION) -> None:
        self.mission = mission           # (seq, total, MISSION_STATE) for MISSION_CURRENT
        self.t_s = t_s
        self.time_usec = round(t_s * 1e6)
        self.time_boot_ms = int(t_s * 1e3 + 1e-6)
        # tuples of floats, converted one float at a time (frames.*_one): the array forms cost 1.7 us each per tick
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = x[0:13].tolist()
        self.p_ned = frames.vec_enu_to_ned_one(px, py, pz)
        self.v_ned = frames.vec_enu_to_ned_one(vx, vy, vz)
        self.q_ned_frd = frames.quat_enu_flu_to_ned_frd_one(qw, qx, qy, qz)
        self.rates_frd = frames.vec_flu_to_frd_one(wx, wy, wz)
        self.commander = commander
        self.home = home
        self.imu = imu
        self._attitude_sp = attitude_sp_enu_flu.copy()
        self.errors_comm = errors_comm
        self.load_permille = load_permille
        self.battery = battery
        self.outputs = outputs           # (4,) motor outputs [0, 1] as commanded (rotor speed / u_max, PX4 SITL's)

    def attitude_sp_ned_frd(self) -> np.ndarray:
        """(5,): q of the on-board attitude setpoint (NED <- FRD), normalised thrust."""
        return np.concatenate([frames.quat_enu_flu_to_ned_frd(self._attitude_sp[:4]), self._attitude_sp[4:]])


def heartbeat(s: Snapshot):
    c = s.commander
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, c.base_mode, c.mode.custom_mode,
                                       c.system_status, 3)


def highres_imu(s: Snapshot):
    """Bias-corrected specific force and rates in body FRD, mag [gauss], baro [hPa, m, degC]; no airspeed sensor,
    so diff_pressure is 0 and its fields_updated bit never set. `id` 0 (the primary IMU)."""
    imu = s.imu()
    (ax, ay, az), (gx, gy, gz), (mx, my, mz) = frames.vec_flu_to_frd(imu.vectors_flu).tolist()
    return M.MAVLink_highres_imu_message(s.time_usec, ax, ay, az, gx, gy, gz, mx, my, mz, imu.abs_pressure_hpa,
                                         0.0, imu.pressure_alt_m, imu.temperature_c, imu.fields_updated, 0)


_POSE_COV = np.full(21, math.nan)
_POSE_COV[[0, 6, 11]] = POSITION_VARIANCE_M2
_POSE_COV[[15, 18, 20]] = ORIENTATION_VARIANCE_RAD2
_VEL_COV = np.full(21, math.nan)
_VEL_COV[[0, 6, 11]] = VELOCITY_VARIANCE_M2_S2
_POSE_COV_LIST, _VEL_COV_LIST = _POSE_COV.tolist(), _VEL_COV.tolist()


def odometry(s: Snapshot):
    """EKF2's vehicle_odometry as streams/ODOMETRY.hpp sends it: pose in LOCAL_NED, velocity in LOCAL_NED
    (child_frame_id = LOCAL_NED, *not* body), q FRD -> NED, bias-corrected body rates FRD."""
    return M.MAVLink_odometry_message(s.time_usec, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED,
                                      *s.p_ned, list(s.q_ned_frd), *s.v_ned, *s.rates_frd, _POSE_COV_LIST,
                                      _VEL_COV_LIST, 0,
                                      M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _euler(s: Snapshot) -> tuple[float, float, float]:
    roll, pitch, yaw = euler_from_quat(np.array(s.q_ned_frd))
    return float(roll), float(pitch), float(yaw)


def attitude(s: Snapshot):
    roll, pitch, yaw = _euler(s)
    return M.MAVLink_attitude_message(s.time_boot_ms, roll, pitch, yaw, *s.rates_frd)


def attitude_quaternion(s: Snapshot):
    return M.MAVLink_attitude_quaternion_message(s.time_boot_ms, *s.q_ned_frd, *s.rates_frd,
                                                 [0.0, 0.0, 0.0, 0.0])


def local_position_ned(s: Snapshot):
    return M.MAVLink_local_position_ned_message(s.time_boot_ms, *s.p_ned, *s.v_ned)


INT16, INT32 = (-2 ** 15, 2 ** 15 - 1), (-2 ** 31, 2 ** 31 - 1)
UINT16_MAX = 2 ** 16 - 1


def _int(value: float, bounds: tuple[int, int], invalid: int = 0) -> int:
    """round(value) clamped to the integer field's bounds; `invalid` for NaN (round would raise on NaN and inf)."""
    if math.isnan(value):
        return invalid
    return round(min(max(value, bounds[0]), bounds[1]))


def global_position(s: Snapshot) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt AMSL [m]) of the local position, by PX4's azimuthal equidistant projection
    around home (lib/geo map_projection_reproject), which is what a flat SITL world implies. NaN for a
    non-finite position."""
    h = s.home
    x, y = float(s.p_ned[0]), float(s.p_ned[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        return math.nan, math.nan, h.alt_amsl_m - float(s.p_ned[2])
    lat0, lon0 = math.radians(h.lat_deg), math.radians(h.lon_deg)
    xr, yr = x / EARTH_RADIUS_M, y / EARTH_RADIUS_M
    c = math.hypot(xr, yr)
    if c < 1e-12:
        return h.lat_deg, h.lon_deg, h.alt_amsl_m - float(s.p_ned[2])
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + xr * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(yr * sin_c, c * math.cos(lat0) * cos_c - xr * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), h.alt_amsl_m - float(s.p_ned[2])


def global_position_int(s: Snapshot):
    lat, lon, alt = global_position(s)
    _, _, yaw = _euler(s)
    hdg = _int(math.degrees(yaw) % 360.0 * 100, (0, 36000)) % 36000 if math.isfinite(yaw) else UINT16_MAX
    vx, vy, vz = (_int(v * 100, INT16) for v in s.v_ned)
    return M.MAVLink_global_position_int_message(s.time_boot_ms, _int(lat * 1e7, INT32), _int(lon * 1e7, INT32),
                                                 _int(alt * 1000, INT32), _int(-float(s.p_ned[2]) * 1000, INT32),
                                                 vx, vy, vz, hdg)


def altitude(s: Snapshot):
    local = -float(s.p_ned[2])
    amsl = s.home.alt_amsl_m + local
    # PX4: monotonic is the barometric altitude; terrain and bottom clearance are unknown without a range sensor.
    return messages.altitude(time_usec=s.time_usec, monotonic_m=amsl, amsl_m=amsl, local_m=local, relative_m=local)


SENSORS_PRESENT = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
                   | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
                   | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK)
# PX4 (streams/SYS_STATUS.hpp) sets a component's health bit unless it reports an error, present or not: a
# vehicle without a fence has GEOFENCE healthy but neither present nor enabled. MAVProxy's fence module announces
# "fence breach" whenever that health bit is clear, which is what the plant sent before.
SENSORS_HEALTH = SENSORS_PRESENT | M.MAV_SYS_STATUS_GEOFENCE
UINT8_MAX, INT8 = 255, (-128, 127)


def _battery_fields(b: BatteryState) -> tuple[int, int, int]:
    """(voltage [mV], current [cA], remaining [%]) with MAVLink's "unknown" values for a missing battery."""
    return (_int(b.voltage_v * 1000, (0, UINT16_MAX - 1), UINT16_MAX), _int(b.current_a * 100, INT16, -1),
            _int(b.remaining * 100, (0, 100), -1))


def sys_status(s: Snapshot):
    voltage_mv, current_ca, remaining_pct = _battery_fields(s.battery)
    return messages.sys_status(sensors_present=SENSORS_PRESENT, sensors_enabled=SENSORS_PRESENT,
                               sensors_health=SENSORS_HEALTH, load_permille=s.load_permille,
                               voltage_mv=voltage_mv, current_ca=current_ca, battery_remaining_pct=remaining_pct,
                               errors_comm=min(s.errors_comm(), 0xFFFF))


# PX4's battery warning thresholds (BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR defaults) on the remaining charge.
CHARGE_STATES = ((0.05, M.MAV_BATTERY_CHARGE_STATE_EMERGENCY), (0.07, M.MAV_BATTERY_CHARGE_STATE_CRITICAL),
                 (0.15, M.MAV_BATTERY_CHARGE_STATE_LOW))


def battery_status(s: Snapshot):
    """BATTERY_STATUS as PX4 sends it without cell voltages: the pack voltage in voltages[0], the other cells
    UINT16_MAX; temperature unknown (INT16_MAX), energy and time remaining unknown."""
    b = s.battery
    voltage_mv, current_ca, remaining_pct = _battery_fields(b)
    state = next((st for limit, st in CHARGE_STATES if b.remaining <= limit), M.MAV_BATTERY_CHARGE_STATE_OK)
    return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, INT16[1],
                                            [voltage_mv] + [UINT16_MAX] * 9, current_ca,
                                            _int(b.used_mah, INT32, -1), -1, remaining_pct, 0, state,
                                            [0, 0, 0, 0], 0, 0)


def _ground_speed(s: Snapshot) -> float:
    return math.hypot(float(s.v_ned[0]), float(s.v_ned[1]))


def vfr_hud(s: Snapshot):
    """VFR_HUD: no airspeed sensor, so airspeed = groundspeed (PX4 does the same without one); heading [deg]
    0..359; throttle [%] the mean motor output; alt AMSL [m]; climb = -vz_ned [m/s]."""
    _, _, yaw = _euler(s)
    heading = _int(math.degrees(yaw) % 360.0, (0, 360)) % 360 if math.isfinite(yaw) else 0
    throttle = _int(float(np.mean(s.outputs)) * 100, (0, 100))
    speed = _ground_speed(s)
    return M.MAVLink_vfr_hud_message(speed, speed, heading, throttle, s.home.alt_amsl_m - float(s.p_ned[2]),
                                     -float(s.v_ned[2]))


# PX4 SITL's simulated GPS (SensorGpsSim): 3D fix with SIM_GPS_USED = 10 satellites, eph 0.9 m, epv 1.78 m,
# hdop 0.7, vdop 1.1, speed accuracy 0.4 m/s. GPS_RAW_INT carries hdop / vdop x 100 in eph / epv, the accuracies
# in h_acc / v_acc [mm] and vel_acc [mm/s] (streams/GPS_RAW_INT.hpp). The position is exact (no GPS noise).
GPS_SATELLITES, GPS_HDOP, GPS_VDOP, GPS_EPH_M, GPS_EPV_M, GPS_SPEED_ACC_M_S = 10, 0.7, 1.1, 0.9, 1.78, 0.4


def gps_raw_int(s: Snapshot):
    lat, lon, alt = global_position(s)
    speed = _ground_speed(s)
    cog = math.degrees(math.atan2(float(s.v_ned[1]), float(s.v_ned[0]))) % 360.0 if speed > 0 else 0.0
    alt_mm = _int(alt * 1000, INT32)
    return M.MAVLink_gps_raw_int_message(s.time_usec, M.GPS_FIX_TYPE_3D_FIX, _int(lat * 1e7, INT32),
                                         _int(lon * 1e7, INT32), alt_mm, round(GPS_HDOP * 100), round(GPS_VDOP * 100),
                                         _int(speed * 100, (0, UINT16_MAX - 1), UINT16_MAX),
                                         _int(cog * 100, (0, 35999), UINT16_MAX) if math.isfinite(cog) else UINT16_MAX,
                                         GPS_SATELLITES, alt_mm, round(GPS_EPH_M * 1000), round(GPS_EPV_M * 1000),
                                         round(GPS_SPEED_ACC_M_S * 1000), 0, 0)


# PX4's PWM outputs (PWM_MAIN_MIN / MAX / DISARM defaults) [us]: output 0..1 maps to MIN..MAX when armed.
PWM_MIN_US, PWM_MAX_US, PWM_DISARMED_US = 1000, 2000, 900
UINT32_MAX = 2 ** 32 - 1


def pwm_us(s: Snapshot) -> list[int]:
    """The four motors' PWM [us]: PWM_DISARMED_US while disarmed, else MIN + output * (MAX - MIN)."""
    if not s.commander.armed:
        return [PWM_DISARMED_US] * 4
    span = PWM_MAX_US - PWM_MIN_US
    return [_int(PWM_MIN_US + min(max(o, 0.0), 1.0) * span, (PWM_MIN_US, PWM_MAX_US), PWM_MIN_US)
            for o in s.outputs.tolist()]


def servo_output_raw(s: Snapshot):
    """SERVO_OUTPUT_RAW port 0: motors 1-4 on channels 1-4, channels 5-16 unused (0); time_usec is a uint32."""
    return M.MAVLink_servo_output_raw_message(s.time_usec & UINT32_MAX, 0, *pwm_us(s), 0, 0, 0, 0,
                                              *([0] * 8))


def actuator_output_status(s: Snapshot):
    """ACTUATOR_OUTPUT_STATUS: the four motor outputs [0, 1] as commanded, `active` the number of outputs (PX4's
    stream sets it from actuator_outputs.noutputs)."""
    outputs = [o if math.isfinite(o) else 0.0 for o in s.outputs.tolist()] if s.commander.armed else [0.0] * 4
    return M.MAVLink_actuator_output_status_message(s.time_usec, 4, outputs + [0.0] * 28)


def extended_sys_state(s: Snapshot):
    # PX4 reports MAV_VTOL_STATE_UNDEFINED for a vehicle that is not a VTOL (streams/EXTENDED_SYS_STATE.hpp).
    return messages.extended_sys_state(landed_state=s.commander.landed_state, vtol_state=M.MAV_VTOL_STATE_UNDEFINED)


def home_position(s: Snapshot):
    h = s.home
    return messages.home_position(latitude_e7=round(h.lat_deg * 1e7), longitude_e7=round(h.lon_deg * 1e7),
                                  altitude_mm=round(h.alt_amsl_m * 1000), position_ned=(0.0, 0.0, 0.0),
                                  time_usec=s.time_usec)


def attitude_target(s: Snapshot):
    sp = s.attitude_sp_ned_frd()
    return M.MAVLink_attitude_target_message(s.time_boot_ms, 0, sp[:4].tolist(), 0.0, 0.0, 0.0, float(sp[4]))


def timesync_request(s: Snapshot):
    return messages.timesync(tc1_ns=0, ts1_ns=round(s.t_s * 1e9))


def system_time(s: Snapshot):
    return M.MAVLink_system_time_message(int(time.time() * 1e6), s.time_boot_ms)


def mission_current(s: Snapshot):
    """MISSION_CURRENT as PX4 sends it (MavlinkMissionManager): the current item, the mission's size and state;
    mission_mode 1 while the vehicle flies the mission (AUTO.MISSION)."""
    seq, total, state = s.mission
    in_mission = int(s.commander.mode is Px4Mode.AUTO_MISSION)
    return M.MAVLink_mission_current_message(seq, total, state, in_mission)


def mission_item_reached(seq: int):
    return M.MAVLink_mission_item_reached_message(seq)


def autopilot_version(uid: int):
    major, minor, patch = PX4_VERSION
    version = major << 24 | minor << 16 | patch << 8 | M.FIRMWARE_VERSION_TYPE_OFFICIAL
    return messages.autopilot_version(capabilities=CAPABILITIES, flight_sw_version=version, uid=uid)


BUILDERS: dict[int, Callable[[Snapshot], object]] = {
    HEARTBEAT: heartbeat, HIGHRES_IMU: highres_imu, ODOMETRY: odometry, M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int, M.MAVLINK_MSG_ID_ALTITUDE: altitude,
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position, M.MAVLINK_MSG_ID_ATTITUDE_TARGET: attitude_target,
    M.MAVLINK_MSG_ID_TIMESYNC: timesync_request, M.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status, M.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int, M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: servo_output_raw,
    M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: actuator_output_status, MISSION_CURRENT: mission_current,
}
