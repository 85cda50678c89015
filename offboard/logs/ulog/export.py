"""A flight's merged rerun recording -> a PX4 ULog (`--ulog FILE.ulg`, `offboard export-ulog`).

Why after the flight, from the merged .rrd, and not as a second live FlightHook: the plant's ground truth exists
only in the plant process and reaches the app only as the plant's part of the recording, merged when the flight
ends; the merged file is complete and valid after Ctrl-C and a killed peer (docs/recording.md), so a ULog made
from it is too, and its values equal the recording's by construction. It costs nothing during the flight (the
conversion of a 30 s flight takes about a second, after the landing) and a flight whose app was killed can be
converted later from its re-merged parts. docs/ulog.md has the topic and field mapping.

Units and frames: sim_time [s] -> timestamp [us] (the plant's clock, as PX4's boot time); world ENU -> NED, body
FLU -> FRD, q_ENU<-FLU -> q_NED<-FRD, all through `mavlink_bridge.frames`. Thrust, torque and motor commands are
PX4's normalised values, from the command's motor speeds through the nominal mixer (`Mixer.realised_normalised`,
what the app sent in actuator mode).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from mavlink_bridge import frames
from mavlink_bridge.px4 import PX4_COMPID, PX4_SYSID
from offboard.logs.ulog import topics as tp
from offboard.logs.ulog.rrd_tables import RrdTables
from offboard.logs.ulog.writer import Topic, ULogWriter
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording import (APP_EVENTS, PLANT_BATTERY, PLANT_EVENTS, PLANT_PARAMETERS,
                                          PLANT_PX4_PARAMETERS, STATUSTEXT, parse_px4_parameters)
from sitl_plant.vehicle.recording_plan import RecordingError
from sitl_plant.vehicle.rotations import euler_zyx, rotmats


def _rows(topic: Topic, t_s: np.ndarray) -> np.ndarray:
    rows = np.zeros(len(t_s), topic.dtype)
    rows["timestamp"] = np.round(t_s * 1e6).astype(np.uint64)
    if "timestamp_sample" in rows.dtype.names:
        rows["timestamp_sample"] = rows["timestamp"]
    return rows


def local_position(topic: Topic, t, p_enu, v_enu, a_enu, yaw_enu) -> np.ndarray:
    r = _rows(topic, t)
    for flag in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid"):
        r[flag] = 1
    for names, vec in ((("x", "y", "z"), p_enu), (("vx", "vy", "vz"), v_enu), (("ax", "ay", "az"), a_enu)):
        ned = frames.vec_enu_to_ned(vec)
        for i, name in enumerate(names):
            r[name] = ned[:, i]
    r["z_deriv"] = r["vz"]
    r["heading"] = frames.yaw_enu_to_ned(yaw_enu)
    return r


def attitude(topic: Topic, t, q_enu_flu, field: str = "q") -> np.ndarray:
    r = _rows(topic, t)
    r[field] = frames.quat_enu_flu_to_ned_frd(q_enu_flu)
    return r


def angular_velocity(topic: Topic, t, rates_flu, rates_dot_flu) -> np.ndarray:
    r = _rows(topic, t)
    r["xyz"] = frames.rates_flu_to_frd(rates_flu)
    r["xyz_derivative"] = frames.rates_flu_to_frd(rates_dot_flu)
    return r


def _estimate(rec: RrdTables, g_m_s2: float, dt_us: int) -> list[tuple[Topic, np.ndarray]]:
    t, p = rec.scalars("estimate/position")
    _, v = rec.scalars("estimate/velocity")
    _, a = rec.scalars("estimate/acceleration")
    _, q = rec.scalars("estimate/quaternion")
    _, w = rec.scalars("estimate/body_rates")
    _, w_dot = rec.scalars("estimate/body_acceleration")
    yaw = euler_zyx(q)[:, 2]
    # sensor_combined: the estimate's specific force and rates, as an IMU in FRD would report them
    f_enu = a + (0.0, 0.0, g_m_s2)
    f_flu = np.einsum("nji,nj->ni", rotmats(q), f_enu)
    imu = _rows(tp.SENSOR_COMBINED, t)
    imu["gyro_rad"] = frames.rates_flu_to_frd(w)
    imu["accelerometer_m_s2"] = frames.vec_flu_to_frd(f_flu)
    imu["gyro_integral_dt"] = imu["accelerometer_integral_dt"] = dt_us
    return [(tp.VEHICLE_LOCAL_POSITION, local_position(tp.VEHICLE_LOCAL_POSITION, t, p, v, a, yaw)),
            (tp.VEHICLE_ATTITUDE, attitude(tp.VEHICLE_ATTITUDE, t, q)),
            (tp.VEHICLE_ANGULAR_VELOCITY, angular_velocity(tp.VEHICLE_ANGULAR_VELOCITY, t, w, w_dot)),
            (tp.SENSOR_COMBINED, imu)]


def _reference(rec: RrdTables) -> list[tuple[Topic, np.ndarray]]:
    t, p = rec.scalars("reference/position")
    _, v = rec.scalars("reference/velocity")
    _, a = rec.scalars("reference/acceleration")
    _, j = rec.scalars("reference/jerk")
    _, yaw = rec.scalars("reference/yaw")
    yaw_ned, yawspeed_ned = frames.yaw_enu_to_ned(yaw[:, 0]), -yaw[:, 1]
    ts = _rows(tp.TRAJECTORY_SETPOINT, t)
    for name, vec in (("position", p), ("velocity", v), ("acceleration", a), ("jerk", j)):
        ts[name] = frames.vec_enu_to_ned(vec)
    ts["yaw"], ts["yawspeed"] = yaw_ned, yawspeed_ned
    lp = _rows(tp.VEHICLE_LOCAL_POSITION_SETPOINT, t)
    for i, axis in enumerate("xyz"):
        lp[axis], lp[f"v{axis}"] = ts["position"][:, i], ts["velocity"][:, i]
    lp["acceleration"] = ts["acceleration"]
    lp["thrust"] = np.nan          # PX4's thrust vector of its position loop: not a quantity of our controllers
    lp["yaw"], lp["yawspeed"] = yaw_ned, yawspeed_ned
    return [(tp.TRAJECTORY_SETPOINT, ts), (tp.VEHICLE_LOCAL_POSITION_SETPOINT, lp)]


def _command(rec: RrdTables, nominal: VehicleParams) -> list[tuple[Topic, np.ndarray]]:
    t, u = rec.scalars("command/motor_speed")
    _, q_sp = rec.scalars("command/attitude_sp")
    _, rates_sp = rec.scalars("command/rates_sp")
    mixer = Mixer(nominal)
    c = mixer.realised_normalised(u) if len(u) else np.empty((0, 4))   # roll, pitch, yaw (FLU), thrust
    thrust_body = np.column_stack((np.zeros((len(t), 2)), -c[:, 3]))   # along -z FRD, PX4's sign
    att = attitude(tp.VEHICLE_ATTITUDE_SETPOINT, t, q_sp, "q_d")
    e = euler_zyx(att["q_d"].astype(np.float64))        # ZYX of q_NED<-FRD: PX4's roll, pitch, yaw
    att["roll_body"], att["pitch_body"], att["yaw_body"] = e[:, 0], e[:, 1], e[:, 2]
    att["thrust_body"] = thrust_body
    rates = _rows(tp.VEHICLE_RATES_SETPOINT, t)
    frd = frames.rates_flu_to_frd(rates_sp)
    rates["roll"], rates["pitch"], rates["yaw"] = frd[:, 0], frd[:, 1], frd[:, 2]
    rates["thrust_body"] = thrust_body
    thrust = _rows(tp.VEHICLE_THRUST_SETPOINT, t)
    thrust["xyz"] = thrust_body
    torque = _rows(tp.VEHICLE_TORQUE_SETPOINT, t)
    torque["xyz"] = frames.vec_flu_to_frd(c[:, :3])
    motors = _rows(tp.ACTUATOR_MOTORS, t)
    motors["control"] = np.nan     # PX4: NaN = motor not present
    motors["control"][:, :4] = u / nominal.motor_speed_max_rad_s
    return [(tp.VEHICLE_ATTITUDE_SETPOINT, att), (tp.VEHICLE_RATES_SETPOINT, rates),
            (tp.VEHICLE_THRUST_SETPOINT, thrust), (tp.VEHICLE_TORQUE_SETPOINT, torque), (tp.ACTUATOR_MOTORS, motors)]


def _groundtruth(rec: RrdTables) -> list[tuple[Topic, np.ndarray]]:
    t, p = rec.scalars("plant/position")
    _, v = rec.scalars("plant/velocity")
    _, q = rec.scalars("plant/quaternion")
    _, w = rec.scalars("plant/body_rates")
    nan = np.full_like(p, np.nan)   # the plant records no acceleration and no angular acceleration
    return [(tp.VEHICLE_LOCAL_POSITION_GROUNDTRUTH,
             local_position(tp.VEHICLE_LOCAL_POSITION_GROUNDTRUTH, t, p, v, nan, euler_zyx(q)[:, 2])),
            (tp.VEHICLE_ATTITUDE_GROUNDTRUTH, attitude(tp.VEHICLE_ATTITUDE_GROUNDTRUTH, t, q)),
            (tp.VEHICLE_ANGULAR_VELOCITY_GROUNDTRUTH,
             angular_velocity(tp.VEHICLE_ANGULAR_VELOCITY_GROUNDTRUTH, t, w, nan))]


def disarm_time(events: list[tuple[float, str, str]]) -> float | None:
    """When the vehicle disarmed after its (first) arming, from the plant's events; None if it never did."""
    armed = False
    for t, _, text in events:
        if text.startswith("Armed"):
            armed = True
        elif armed and text.startswith("Disarmed"):
            return t
    return None


def _after(t: np.ndarray, t_from: float, t_to: float) -> np.ndarray:
    return (t > t_from + 1e-9) & (t <= t_to + 1e-9)


def landing_part(rec: RrdTables, g_m_s2: float, dt_us: int, t_from: float, t_to: float,
                 u_max_rad_s: float) -> dict[Topic, np.ndarray]:
    """The rows PX4 would log between the app's last control step and the disarm, while the vehicle's own Land
    mode flies it down (the app no longer steps): the estimate topics from the plant's state, which is what the
    plant's estimator says (it sends its true state as ODOMETRY); acceleration and angular acceleration as finite
    differences of it; actuator_motors from the motor commands the on-board loops gave (output = u_c / u_max,
    PX4 SITL's semantics). The setpoint topics carry NaN there: the setpoints were PX4's Land mode's, not ours,
    and the plant does not record them."""
    t, p = rec.scalars("plant/position")
    keep = _after(t, t_from, t_to)
    if not keep.any():
        return {}
    _, v = rec.scalars("plant/velocity")
    _, q = rec.scalars("plant/quaternion")
    _, w = rec.scalars("plant/body_rates")
    a = np.gradient(v, t, axis=0) if len(t) > 1 else np.zeros_like(v)
    w_dot = np.gradient(w, t, axis=0) if len(t) > 1 else np.zeros_like(w)
    t, p, v, a, q, w, w_dot = (x[keep] for x in (t, p, v, a, q, w, w_dot))
    yaw = euler_zyx(q)[:, 2]
    f_flu = np.einsum("nji,nj->ni", rotmats(q), a + (0.0, 0.0, g_m_s2))
    imu = _rows(tp.SENSOR_COMBINED, t)
    imu["gyro_rad"] = frames.rates_flu_to_frd(w)
    imu["accelerometer_m_s2"] = frames.vec_flu_to_frd(f_flu)
    imu["gyro_integral_dt"] = imu["accelerometer_integral_dt"] = dt_us
    out = {tp.VEHICLE_LOCAL_POSITION: local_position(tp.VEHICLE_LOCAL_POSITION, t, p, v, a, yaw),
           tp.VEHICLE_ATTITUDE: attitude(tp.VEHICLE_ATTITUDE, t, q),
           tp.VEHICLE_ANGULAR_VELOCITY: angular_velocity(tp.VEHICLE_ANGULAR_VELOCITY, t, w, w_dot),
           tp.SENSOR_COMBINED: imu}
    if rec.has("plant/motor_command"):
        tm, u = rec.scalars("plant/motor_command")
        km = _after(tm, t_from, t_to)
        motors = _rows(tp.ACTUATOR_MOTORS, tm[km])
        motors["control"] = np.nan
        motors["control"][:, :4] = u[km] / u_max_rad_s
        out[tp.ACTUATOR_MOTORS] = motors
    for topic in (tp.TRAJECTORY_SETPOINT, tp.VEHICLE_LOCAL_POSITION_SETPOINT, tp.VEHICLE_ATTITUDE_SETPOINT,
                  tp.VEHICLE_RATES_SETPOINT, tp.VEHICLE_THRUST_SETPOINT, tp.VEHICLE_TORQUE_SETPOINT):
        rows = _rows(topic, t)
        for name in rows.dtype.names:
            if name not in ("timestamp", "timestamp_sample"):
                rows[name] = np.nan
        out[topic] = rows
    return out


def battery_status(rec: RrdTables) -> np.ndarray:
    """battery_status from the plant's plant/battery rows (voltage [V], current [A], used [mAh], remaining)."""
    t, b = rec.scalars(PLANT_BATTERY.path)
    r = _rows(tp.BATTERY_STATUS, t)
    r["connected"] = 1
    for k, name in enumerate(("voltage_v", "current_a", "discharged_mah", "remaining")):
        r[name] = b[:, k]
    return r


_MODE = re.compile(r"^mode (\S+)$")
_ARMED = ("Armed", "armed")                        # the plant's events; the app's "armed"
_DISARMED = ("Disarmed", "disarm accepted")        # the plant's; the app's answer to its disarm command


def vehicle_status(events: list[tuple[float, str, str]], t0: float) -> np.ndarray:
    """One vehicle_status row at t0 and one at every mode or arming change among `events` (the plant's, or the
    app's when the recording has no plant part: those carry the last control step's time)."""
    times, arming, nav = [t0], [tp.ARMING_STATE_DISARMED], [tp.NAV_STATE_BY_LABEL["AUTO.LOITER"]]
    for t, _, text in events:
        mode = _MODE.match(text)
        state = (arming[-1], tp.NAV_STATE_BY_LABEL.get(mode.group(1), nav[-1])) if mode else \
            (tp.ARMING_STATE_ARMED, nav[-1]) if text.startswith(_ARMED) else \
            (tp.ARMING_STATE_DISARMED, nav[-1]) if text.startswith(_DISARMED) else None
        if state is not None and state != (arming[-1], nav[-1]):
            times.append(max(t, times[-1]))
            arming.append(state[0])
            nav.append(state[1])
    r = _rows(tp.VEHICLE_STATUS, np.array(times))
    r["arming_state"], r["nav_state"] = arming, nav
    r["vehicle_type"], r["system_type"] = tp.VEHICLE_TYPE_ROTARY_WING, tp.MAV_TYPE_QUADROTOR
    r["system_id"], r["component_id"] = PX4_SYSID, PX4_COMPID
    return r


def parameters(markdown: str | None) -> dict[str, float]:
    """The plant's true vehicle parameters from its `plant/parameters` table; vectors as NAME_0, NAME_1, ..."""
    out: dict[str, float] = {}
    for line in (markdown or "").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2 or cells[0] in ("field", "") or cells[0].startswith("-"):
            continue
        values = re.findall(r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?", cells[1])
        if len(values) == 1:
            out[cells[0]] = float(values[0])
        else:
            out.update({f"{cells[0]}_{i}": float(v) for i, v in enumerate(values)})
    return out


REQUIRED = ("estimate/position", "reference/position", "command/motor_speed")


def export_ulog(rrd: str | os.PathLike, out: str | os.PathLike, nominal: VehicleParams,
                control_dt_s: float = 0.004) -> str:
    """Write `out` (.ulg) from the merged recording `rrd`; a one-line summary. RecordingError when the
    recording lacks the app's rows (a plant-only part) or cannot be read."""
    rec = RrdTables.read(rrd)
    missing = [e for e in REQUIRED if not rec.has(e)]
    if missing:
        raise RecordingError(f"--ulog: {rrd} has no {', '.join(missing)} rows (no control step was recorded)")
    topics = _estimate(rec, nominal.gravity_m_s2, round(control_dt_s * 1e6)) + _reference(rec) + \
        _command(rec, nominal)
    first_t = min(float(rows["timestamp"][0]) for _, rows in topics) / 1e6
    truth = rec.has("plant/position")
    if truth:
        topics += _groundtruth(rec)
        first_t = min(first_t, rec.scalars("plant/position")[0][0])
    battery = rec.has(PLANT_BATTERY.path)
    if battery:
        topics.append((tp.BATTERY_STATUS, battery_status(rec)))
    events = rec.texts(PLANT_EVENTS) or rec.texts(APP_EVENTS)
    landing = ""
    if truth:
        # PX4 logs from arming to disarm (SDLOG_MODE 0): the landing after the app's last step too
        last_step = float(topics[0][1]["timestamp"][-1]) / 1e6
        plant_t = rec.scalars("plant/position")[0]
        t_end = disarm_time(events)
        t_end = float(plant_t[-1]) if t_end is None else t_end
        true = parameters(rec.document(PLANT_PARAMETERS))
        extra = landing_part(rec, nominal.gravity_m_s2, round(control_dt_s * 1e6), last_step, t_end,
                             true.get("motor_speed_max_rad_s", nominal.motor_speed_max_rad_s))
        topics = [(topic, np.concatenate((rows, extra[topic])) if topic in extra else rows) for topic, rows in topics]
        if extra:
            landing = f"; the landing's {t_end - last_step:.1f} s to the disarm from the plant's state"
    topics.append((tp.VEHICLE_STATUS, vehicle_status(events, first_t)))
    w = ULogWriter(start_us=0)
    for key, value in (("sys_name", "mrise-offboard"), ("ver_hw", "MRISE_SITL_PLANT"), ("sys_os_name", "Linux"),
                       ("sys_toolchain", "python"), ("ver_sw", "0.1.0"), ("sys_mcu", "sitl-plant (simulated)")):
        w.info(key, value)
    w.info("time_ref_utc", 0)
    for name, value in parameters(rec.document(PLANT_PARAMETERS)).items():
        w.parameter(name, value)
    px4 = rec.timed_documents(PLANT_PX4_PARAMETERS)
    for name, value in (parse_px4_parameters(px4[0][1]) if px4 else {}).items():   # at the (first) arming, as PX4
        w.parameter(name, value)
    for topic, rows in sorted(topics, key=lambda item: tp.FLIGHT_TOPICS.index(item[0])):
        w.data(topic, rows)
    for entity, prefix in ((STATUSTEXT, ""), (APP_EVENTS, "offboard: "), (PLANT_EVENTS, "sitl-plant: ")):
        for t, level, text in rec.texts(entity):
            w.log(round(t * 1e6), prefix + text, level)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    w.write(out)
    return (f"ulog: {out} ({len(topics)} topics, {sum(len(r) for _, r in topics)} samples, "
            f"{w.messages} log messages"
            + landing + ("" if px4 else "; no PX4 parameters: the recording has no plant/px4_parameters")
            + ("" if battery else "; no battery_status: the recording has no plant/battery")
            + ("" if truth else "; no *_groundtruth: the recording has no plant part") + ")")

