"""Typed constructors for the messages this project sends, with MAVLink's units and frames (NED / FRD).

Each function returns a pymavlink `MAVLink_*_message` ready for `Link.encode`. Arguments are keyword-only, named
after the MAVLink field or with the frame in the name (`q_ned_frd`, `rates_frd`), and default to PX4's usual
"not set" value (NaN for unused setpoint fields and covariances, zero for ids and counters). Conversion from the
project's ENU/FLU happens in `mavlink_bridge.frames`, not here. Strings take `str` and are encoded as ASCII/UTF-8
and cut to the field's length. Field meanings: common.xml; PX4 usage: ../shared/reference/px4-mavlink.md.
"""
from __future__ import annotations

import math
import struct
from collections.abc import Sequence

from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.codec import register_message

NAN = math.nan
_NAN21 = (NAN,) * 21
_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)

# SET_ATTITUDE_TARGET.type_mask (ATTITUDE_TARGET_TYPEMASK; MAVSDK offboard_impl.cpp)
ATTITUDE_MASK_RATES_THRUST = 128          # ATTITUDE_IGNORE: body rates + thrust (MAVSDK set_attitude_rate)
ATTITUDE_MASK_ATTITUDE_THRUST = 7         # all three body rates ignored (MAVSDK set_attitude)
# SET_POSITION_TARGET_LOCAL_NED.type_mask (POSITION_TARGET_TYPEMASK; MAVSDK offboard_impl.cpp)
POSITION_MASK_POSITION = 0x9F8
POSITION_MASK_VELOCITY = 0x9C7
POSITION_MASK_POSITION_VELOCITY = 0x9C0
POSITION_MASK_POSITION_VELOCITY_ACCELERATION = 0x800
POSITION_MASK_ACCELERATION = 0xC3F


def _text(value: str | bytes, length: int) -> bytes:
    raw = value.encode("utf-8") if isinstance(value, str) else bytes(value)
    return raw[:length]


def _vec(values: Sequence[float], n: int, name: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{name} needs {n} elements, got {len(out)}")
    return out


# --- link and system ---------------------------------------------------------------------------------------------
def heartbeat(*, mav_type: int = M.MAV_TYPE_GCS, autopilot: int = M.MAV_AUTOPILOT_INVALID, base_mode: int = 0,
              custom_mode: int = 0, system_status: int = M.MAV_STATE_ACTIVE) -> M.MAVLink_heartbeat_message:
    """A HEARTBEAT (field `type` is `mav_type` here); the defaults are a ground-station / offboard-app heartbeat
    (MAVSDK as GCS). PX4's own: px4.heartbeat."""
    return M.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, system_status, 3)


def sys_status(*, sensors_present: int = 0, sensors_enabled: int = 0, sensors_health: int = 0, load_permille: int = 0,
               voltage_mv: int = 0xFFFF, current_ca: int = -1, battery_remaining_pct: int = -1,
               drop_rate_comm_cpct: int = 0, errors_comm: int = 0) -> M.MAVLink_sys_status_message:
    """SYS_STATUS; voltage UINT16_MAX and current / remaining -1 mean "no battery" (PX4 streams/SYS_STATUS.hpp)."""
    return M.MAVLink_sys_status_message(sensors_present, sensors_enabled, sensors_health, load_permille, voltage_mv,
                                        current_ca, battery_remaining_pct, drop_rate_comm_cpct, errors_comm, 0, 0, 0, 0)


def extended_sys_state(*, landed_state: int,
                       vtol_state: int = M.MAV_VTOL_STATE_MC) -> M.MAVLink_extended_sys_state_message:
    """EXTENDED_SYS_STATE; landed_state MAV_LANDED_STATE (ON_GROUND 1, IN_AIR 2, TAKEOFF 3, LANDING 4)."""
    return M.MAVLink_extended_sys_state_message(vtol_state, landed_state)


STATUSTEXT_CHUNK = 50          # bytes of text per STATUSTEXT
STATUSTEXT_MAX = 127           # PX4's mavlink_log limit (MAVLINK_LOG_MAXLEN): longer texts are cut there


def statustext(text: str, *, severity: int = M.MAV_SEVERITY_INFO) -> M.MAVLink_statustext_message:
    """One STATUSTEXT, cut to the field's 50 bytes (a text that fits; `statustexts` chunks longer ones)."""
    return M.MAVLink_statustext_message(severity, _text(text, STATUSTEXT_CHUNK))


def statustexts(text: str, *, severity: int = M.MAV_SEVERITY_INFO,
                chunk_id: int = 1) -> list[M.MAVLink_statustext_message]:
    """`text` as MAVLink 2 sends it: one STATUSTEXT (id 0) when it fits in 50 bytes, otherwise chunks of 50 bytes
    sharing `chunk_id` (1..65535, a new one per text) with chunk_seq 0, 1, ...; the last chunk is shorter than 50
    bytes, so a text of an exact multiple ends with an empty chunk, as the spec's receivers expect. Cut at 127
    bytes as PX4 cuts (a cut may split a UTF-8 character; receivers replace it)."""
    raw = _text(text, STATUSTEXT_MAX)
    if len(raw) <= STATUSTEXT_CHUNK:
        return [M.MAVLink_statustext_message(severity, raw)]
    if not 1 <= chunk_id <= 0xFFFF:
        raise ValueError(f"STATUSTEXT id: must be in [1, 65535], got {chunk_id}")
    chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw) + 1, STATUSTEXT_CHUNK)]
    return [M.MAVLink_statustext_message(severity, c, chunk_id, k) for k, c in enumerate(chunks)]


def radio_status(*, rssi: int = 255, remrssi: int = 255, txbuf: int = 100, noise: int = 255, remnoise: int = 255,
                 rxerrors: int = 0, fixed: int = 0) -> M.MAVLink_radio_status_message:
    """RADIO_STATUS; 255 is "unknown" for the signal fields, txbuf is the free buffer [%]."""
    return M.MAVLink_radio_status_message(rssi, remrssi, txbuf, noise, remnoise, rxerrors, fixed)


def timesync(*, tc1_ns: int, ts1_ns: int) -> M.MAVLink_timesync_message:
    """TIMESYNC: a request has tc1 = 0 and ts1 = our time [ns]; the answer has tc1 = the answerer's time."""
    return M.MAVLink_timesync_message(tc1_ns, ts1_ns)


def autopilot_version(*, capabilities: int = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                                              | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                                              | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                                              | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                                              | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT),
                      flight_sw_version: int = 0, uid: int = 0, vendor_id: int = 0,
                      product_id: int = 0) -> M.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION (the answer to REQUEST_MESSAGE 148).

    flight_sw_version is major << 24 | minor << 16 | patch << 8 | release type."""
    return M.MAVLink_autopilot_version_message(capabilities, flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                               vendor_id, product_id, uid)


# --- commands ------------------------------------------------------------------------------------------------------
def command_long(command: int, params: Sequence[float] = (), *, target_system: int, target_component: int,
                 confirmation: int = 0) -> M.MAVLink_command_long_message:
    """COMMAND_LONG with up to 7 params (missing ones are 0); confirmation counts retransmissions."""
    p = [float(v) for v in params]
    if len(p) > 7:
        raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(p)}")
    p += [0.0] * (7 - len(p))
    return M.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def command_ack(command: int, result: int, *, target_system: int = 0, target_component: int = 0, progress: int = 0,
                result_param2: int = 0) -> M.MAVLink_command_ack_message:
    """COMMAND_ACK; PX4 sets target_system/component to the requester's ids. progress [%] for IN_PROGRESS."""
    return M.MAVLink_command_ack_message(command, result, progress, result_param2, target_system, target_component)


def set_mode(*, target_system: int, base_mode: int, custom_mode: int) -> M.MAVLink_set_mode_message:
    """SET_MODE (deprecated in favour of MAV_CMD_DO_SET_MODE, still handled by PX4)."""
    return M.MAVLink_set_mode_message(target_system, base_mode, custom_mode)


# --- parameters ----------------------------------------------------------------------------------------------------
def param_value(param_id: str, value: float, *, param_count: int, param_index: int,
                param_type: int = M.MAV_PARAM_TYPE_REAL32) -> M.MAVLink_param_value_message:
    """PARAM_VALUE; param_id up to 16 characters."""
    return M.MAVLink_param_value_message(_text(param_id, 16), value, param_type, param_count, param_index)


def param_request_list(*, target_system: int, target_component: int) -> M.MAVLink_param_request_list_message:
    return M.MAVLink_param_request_list_message(target_system, target_component)


def param_request_read(param_id: str = "", *, target_system: int, target_component: int,
                       param_index: int = -1) -> M.MAVLink_param_request_read_message:
    """PARAM_REQUEST_READ by name (param_index -1) or by index."""
    return M.MAVLink_param_request_read_message(target_system, target_component, _text(param_id, 16), param_index)


def param_set(param_id: str, value: float, *, target_system: int, target_component: int,
              param_type: int = M.MAV_PARAM_TYPE_REAL32) -> M.MAVLink_param_set_message:
    return M.MAVLink_param_set_message(target_system, target_component, _text(param_id, 16), value, param_type)


# --- telemetry (NED / FRD) -----------------------------------------------------------------------------------------
def highres_imu(*, time_usec: int, acc_frd: Sequence[float], gyro_frd: Sequence[float],
                mag_frd: Sequence[float] = (0.0, 0.0, 0.0), abs_pressure_hpa: float = 1013.25,
                diff_pressure_hpa: float = 0.0, pressure_alt_m: float = 0.0, temperature_degc: float = 20.0,
                fields_updated: int = 0x1FFF) -> M.MAVLink_highres_imu_message:
    """HIGHRES_IMU: specific force [m/s^2] and rates [rad/s] in body FRD, mag [gauss]; fields_updated bit mask."""
    ax, ay, az = _vec(acc_frd, 3, "acc_frd")
    gx, gy, gz = _vec(gyro_frd, 3, "gyro_frd")
    mx, my, mz = _vec(mag_frd, 3, "mag_frd")
    return M.MAVLink_highres_imu_message(time_usec, ax, ay, az, gx, gy, gz, mx, my, mz, abs_pressure_hpa,
                                         diff_pressure_hpa, pressure_alt_m, temperature_degc, fields_updated)


def odometry(*, time_usec: int, position_ned: Sequence[float], q_ned_frd: Sequence[float],
             velocity_ned: Sequence[float], rates_frd: Sequence[float],
             pose_covariance: Sequence[float] = _NAN21, velocity_covariance: Sequence[float] = _NAN21,
             frame_id: int = M.MAV_FRAME_LOCAL_NED, child_frame_id: int = M.MAV_FRAME_LOCAL_NED,
             reset_counter: int = 0, estimator_type: int = M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
             quality_pct: int = 100) -> M.MAVLink_odometry_message:
    """ODOMETRY as PX4 streams it: position and velocity in LOCAL_NED (child frame LOCAL_NED), q body FRD -> NED,
    body rates FRD [rad/s]; covariances are 21-element upper triangles, NaN = unknown."""
    x, y, z = _vec(position_ned, 3, "position_ned")
    vx, vy, vz = _vec(velocity_ned, 3, "velocity_ned")
    p, q, r = _vec(rates_frd, 3, "rates_frd")
    return M.MAVLink_odometry_message(time_usec, frame_id, child_frame_id, x, y, z, _vec(q_ned_frd, 4, "q_ned_frd"),
                                      vx, vy, vz, p, q, r, _vec(pose_covariance, 21, "pose_covariance"),
                                      _vec(velocity_covariance, 21, "velocity_covariance"), reset_counter,
                                      estimator_type, quality_pct)


def attitude(*, time_boot_ms: int, roll: float, pitch: float, yaw: float,
             rates_frd: Sequence[float]) -> M.MAVLink_attitude_message:
    """ATTITUDE: ZYX Euler angles of body FRD in NED [rad], body rates [rad/s]."""
    p, q, r = _vec(rates_frd, 3, "rates_frd")
    return M.MAVLink_attitude_message(time_boot_ms, roll, pitch, yaw, p, q, r)


def attitude_quaternion(*, time_boot_ms: int, q_ned_frd: Sequence[float],
                        rates_frd: Sequence[float]) -> M.MAVLink_attitude_quaternion_message:
    """ATTITUDE_QUATERNION: q1..q4 = w, x, y, z (body FRD -> NED), body rates [rad/s]."""
    w, x, y, z = _vec(q_ned_frd, 4, "q_ned_frd")
    p, q, r = _vec(rates_frd, 3, "rates_frd")
    return M.MAVLink_attitude_quaternion_message(time_boot_ms, w, x, y, z, p, q, r, [0.0, 0.0, 0.0, 0.0])


def local_position_ned(*, time_boot_ms: int, position_ned: Sequence[float],
                       velocity_ned: Sequence[float]) -> M.MAVLink_local_position_ned_message:
    """LOCAL_POSITION_NED [m, m/s]."""
    x, y, z = _vec(position_ned, 3, "position_ned")
    vx, vy, vz = _vec(velocity_ned, 3, "velocity_ned")
    return M.MAVLink_local_position_ned_message(time_boot_ms, x, y, z, vx, vy, vz)


def altitude(*, time_usec: int, monotonic_m: float, amsl_m: float, local_m: float, relative_m: float,
             terrain_m: float = NAN, bottom_clearance_m: float = NAN) -> M.MAVLink_altitude_message:
    """ALTITUDE [m], up positive (local = -z_NED)."""
    return M.MAVLink_altitude_message(time_usec, monotonic_m, amsl_m, local_m, relative_m, terrain_m,
                                      bottom_clearance_m)


def home_position(*, latitude_e7: int, longitude_e7: int, altitude_mm: int, position_ned: Sequence[float],
                  q_ned: Sequence[float] = _IDENTITY_Q, time_usec: int = 0) -> M.MAVLink_home_position_message:
    """HOME_POSITION: WGS84 [degE7, degE7, mm AMSL] and local NED [m]; approach vector left at NaN."""
    x, y, z = _vec(position_ned, 3, "position_ned")
    return M.MAVLink_home_position_message(latitude_e7, longitude_e7, altitude_mm, x, y, z, _vec(q_ned, 4, "q_ned"),
                                           NAN, NAN, NAN, time_usec)


def attitude_target(*, time_boot_ms: int, type_mask: int, q_ned_frd: Sequence[float], rates_frd: Sequence[float],
                    thrust: float) -> M.MAVLink_attitude_target_message:
    """ATTITUDE_TARGET: the attitude setpoint the vehicle is tracking (normalized thrust 0..1)."""
    p, q, r = _vec(rates_frd, 3, "rates_frd")
    return M.MAVLink_attitude_target_message(time_boot_ms, type_mask, _vec(q_ned_frd, 4, "q_ned_frd"), p, q, r, thrust)


def position_target_local_ned(*, time_boot_ms: int, type_mask: int, position_ned: Sequence[float] = (NAN,) * 3,
                              velocity_ned: Sequence[float] = (NAN,) * 3,
                              acceleration_ned: Sequence[float] = (NAN,) * 3, yaw: float = NAN, yaw_rate: float = NAN,
                              coordinate_frame: int = M.MAV_FRAME_LOCAL_NED
                              ) -> M.MAVLink_position_target_local_ned_message:
    """POSITION_TARGET_LOCAL_NED: the position setpoint the vehicle is tracking."""
    return M.MAVLink_position_target_local_ned_message(
        time_boot_ms, coordinate_frame, type_mask, *_vec(position_ned, 3, "position_ned"),
        *_vec(velocity_ned, 3, "velocity_ned"), *_vec(acceleration_ned, 3, "acceleration_ned"), yaw, yaw_rate)


def actuator_control_target(*, time_usec: int, controls: Sequence[float],
                            group_mlx: int = 0) -> M.MAVLink_actuator_control_target_message:
    """ACTUATOR_CONTROL_TARGET: 8 normalized controls of one group."""
    return M.MAVLink_actuator_control_target_message(time_usec, group_mlx, _vec(controls, 8, "controls"))


# --- offboard setpoints (what the app sends) -------------------------------------------------------------------------
def set_attitude_target(*, target_system: int, target_component: int, thrust: float,
                        q_ned_frd: Sequence[float] = _IDENTITY_Q, rates_frd: Sequence[float] = (0.0, 0.0, 0.0),
                        type_mask: int = ATTITUDE_MASK_RATES_THRUST,
                        time_boot_ms: int = 0) -> M.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET: q NED -> FRD (w, x, y, z), body rates FRD [rad/s], normalized thrust 0..1 along -z FRD.

    The default mask is body rates + thrust (PX4 needs roll and pitch rates both un-ignored for rates)."""
    p, q, r = _vec(rates_frd, 3, "rates_frd")
    return M.MAVLink_set_attitude_target_message(time_boot_ms, target_system, target_component, type_mask,
                                                 _vec(q_ned_frd, 4, "q_ned_frd"), p, q, r, thrust)


def set_position_target_local_ned(*, target_system: int, target_component: int, type_mask: int,
                                  position_ned: Sequence[float] = (NAN,) * 3,
                                  velocity_ned: Sequence[float] = (NAN,) * 3,
                                  acceleration_ned: Sequence[float] = (NAN,) * 3, yaw: float = NAN,
                                  yaw_rate: float = NAN, coordinate_frame: int = M.MAV_FRAME_LOCAL_NED,
                                  time_boot_ms: int = 0) -> M.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED [m, m/s, m/s^2, rad, rad/s]; see the POSITION_MASK_* constants."""
    return M.MAVLink_set_position_target_local_ned_message(
        time_boot_ms, target_system, target_component, coordinate_frame, type_mask,
        *_vec(position_ned, 3, "position_ned"), *_vec(velocity_ned, 3, "velocity_ned"),
        *_vec(acceleration_ned, 3, "acceleration_ned"), yaw, yaw_rate)


def set_actuator_control_target(*, target_system: int, target_component: int, controls: Sequence[float],
                                group_mlx: int = 0,
                                time_usec: int = 0) -> M.MAVLink_set_actuator_control_target_message:
    """SET_ACTUATOR_CONTROL_TARGET: 8 normalized controls (PX4 <= v1.13 only; v1.14+ ignores it)."""
    return M.MAVLink_set_actuator_control_target_message(time_usec, group_mlx, target_system, target_component,
                                                         _vec(controls, 8, "controls"))


# --- PROTOCOL_VERSION (300) ------------------------------------------------------------------------------------
# Not in any dialect pymavlink 2.4.50 ships (common, all, development: its common.xml has no message 300), so
# defined here from the MAVLink definition (common.xml, mavlink.io "MAVLink Versions") and registered with the
# codec, which then frames, signs and parses it like a generated message. CRC_EXTRA 217 is the definition's
# (mavgen's hash of "PROTOCOL_VERSION" and its fields); a pymavlink peer without the message skips the frame.
MAVLINK_MSG_ID_PROTOCOL_VERSION = 300
PROTOCOL_VERSION_CRC_EXTRA = 217


class MAVLink_protocol_version_message(M.MAVLink_message):
    """PROTOCOL_VERSION: version, min_version, max_version (100 x MAVLink major version; uint16), then the first 8
    bytes of the git hashes of the message definitions and of the C library (uint8[8] each, zeros: unknown)."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames            # the uint16 fields first: already in wire order
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name: dict = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = PROTOCOL_VERSION_CRC_EXTRA
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int, spec_version_hash: Sequence[int],
                 library_version_hash: Sequence[int]) -> None:
        M.MAVLink_message.__init__(self, MAVLINK_MSG_ID_PROTOCOL_VERSION, "PROTOCOL_VERSION")
        self._fieldnames = self.fieldnames
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)


register_message(MAVLink_protocol_version_message)


def protocol_version(*, version: int = 200, min_version: int = 100, max_version: int = 200,
                     spec_version_hash: bytes = bytes(8),
                     library_version_hash: bytes = bytes(8)) -> MAVLink_protocol_version_message:
    """PROTOCOL_VERSION as PX4 answers it on a MAVLink 2 link (Mavlink::send_protocol_version: version 200,
    min 100, max 200)."""
    if len(spec_version_hash) != 8 or len(library_version_hash) != 8:
        raise ValueError("PROTOCOL_VERSION hashes are 8 bytes each")
    return MAVLink_protocol_version_message(version, min_version, max_version, list(spec_version_hash),
                                            list(library_version_hash))
