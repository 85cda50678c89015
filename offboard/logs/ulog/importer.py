"""A PX4 log -> a rerun recording with the project's entity paths and default layout (`offboard import-ulog`).

So that a real PX4 flight and a simulated one are scrubbed side by side in the same panels: the estimate
(vehicle_local_position, vehicle_attitude, vehicle_angular_velocity) under estimate/*, the setpoints under
reference/* and command/*, PX4 SITL's ground truth (*_groundtruth) under plant/*, vehicle_status changes under
plant/events, the logged messages under link/statustext and the parameters under plant/parameters. NED/FRD ->
ENU/FLU through `mavlink_bridge.frames`; sim_time = (timestamp - the log's start) [s]. Only
vehicle_local_position (x, y, z) is required; what else the log lacks is named in the summary line, and its panels
stay empty. PX4 releases differ in their topics' fields (issue 27: a KeyError on a field an older
vehicle_local_position lacks): a field a release does not log is skipped with its entity, and named in the summary
("skipped, not in this release: topic.field, ..."). Instance 0 of a multi-instance topic is imported (the others
are named); dropouts and appended data are pyulog's (it reads both). The recording is written to a hidden file
beside `out` and renamed over it only once complete and verified (mavlink_bridge.files: a device, a directory or a
symbolic link at `out` is refused), so a damaged log leaves no partial .rrd. docs/ulog.md has the table.
"""
from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

import numpy as np
import rerun as rr

from mavlink_bridge import frames
from mavlink_bridge.files import check_output, replace_checked
from offboard.logs.blueprint import default_blueprint
from offboard.logs.recorder import log_desired_styles
from offboard.logs.rrd import verify
from offboard.logs.ulog import topics as tp
from offboard.logs.ulog.reading import UlogError, columns, has_topic, open_ulog, topic, vector
from sitl_plant.vehicle.recording import (APP_CHANNELS, DESIRED, ESTIMATE_AXES, ESTIMATE_POSE, FLOWN_PATH,
                                          PLANT_BATTERY, PLANT_CHANNELS, PLANT_EULER, PLANT_EVENTS, PLANT_PARAMETERS,
                                          SIM_TIMELINE, STATUSTEXT, VEHICLE, log_series_names, open_stream, pose_send,
                                          send_scalar, time_columns)
from sitl_plant.vehicle.recording_plan import staging_path
from sitl_plant.vehicle.rotations import euler_zyx

REQUIRED = "vehicle_local_position"
_LEVELS = {"EMERGENCY": "CRITICAL", "ALERT": "CRITICAL", "CRITICAL": "CRITICAL", "ERROR": "ERROR",
           "WARNING": "WARN", "NOTICE": "INFO", "INFO": "INFO", "DEBUG": "DEBUG"}


def _time(log, data) -> np.ndarray:
    return (data["timestamp"].astype(np.int64) - int(log.start_timestamp)) / 1e6


def _at(t_from: np.ndarray, values: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """The latest sample of `values` at or before each of `t_to` (the first one before it starts)."""
    i = np.clip(np.searchsorted(t_from, t_to, side="right") - 1, 0, len(t_from) - 1)
    return values[i]


class _Importer:
    def __init__(self, log, path: Path, rec: rr.RecordingStream) -> None:
        self.log, self.path, self.rec = log, path, rec
        self.imported: list[str] = []
        self.skipped: list[str] = []          # "topic.field" this log's release does not have

    def has(self, data, name: str, *fields: str) -> bool:
        """Whether topic `name`'s `data` has every field (an array field by its name: "q" for q[0..]); the
        missing ones are noted for the summary line."""
        missing = [f for f in fields if f not in data and f"{f}[0]" not in data]
        self.skipped += [f"{name}.{f}" for f in missing if f"{name}.{f}" not in self.skipped]
        return not missing

    def get(self, name: str):
        if not has_topic(self.log, name):
            return None
        self.imported.append(name)
        return topic(self.log, self.path, name)

    def scalar(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        send_scalar(self.rec, entity, time_columns(t), np.ascontiguousarray(values, dtype=np.float64))

    def state(self, suffix: str = "", prefix: str = "estimate", pose: str = ESTIMATE_POSE):
        """vehicle_local_position<suffix>, vehicle_attitude<suffix>, vehicle_angular_velocity<suffix> as
        <prefix>/* entities, each at its own topic's times, and the pose at the local position's; (t, p_enu) or
        None without the local position. The estimate has acceleration entities, the truth (plant/*) has not."""
        name = "vehicle_local_position" + suffix
        lp = self.get(name)
        if lp is None:
            return None
        if not self.has(lp, name, "x", "y", "z"):
            raise UlogError(f"{self.path}: {name} has no {', '.join(f for f in 'xyz' if f not in lp)} field: "
                            f"no position to import")
        estimate = prefix == "estimate"
        t = _time(self.log, lp)
        p = frames.vec_ned_to_enu(columns(lp, "x", "y", "z"))
        self.scalar(f"{prefix}/position", t, p)
        if self.has(lp, name, "vx", "vy", "vz"):
            self.scalar(f"{prefix}/velocity", t, frames.vec_ned_to_enu(columns(lp, "vx", "vy", "vz")))
        if estimate and self.has(lp, name, "ax", "ay", "az"):
            self.scalar(f"{prefix}/acceleration", t, frames.vec_ned_to_enu(columns(lp, "ax", "ay", "az")))
        att = self.get("vehicle_attitude" + suffix)
        if att is not None and self.has(att, "vehicle_attitude" + suffix, "q"):
            ta, q = _time(self.log, att), frames.quat_ned_frd_to_enu_flu(vector(att, "q", 4))
            self.scalar(f"{prefix}/quaternion", ta, q)
            self.scalar(f"{prefix}/euler", ta, euler_zyx(q))
        else:   # the heading, level (or none: north): the 3D view still has a pose
            heading = lp["heading"].astype(float) if self.has(lp, name, "heading") else np.zeros(len(t))
            ta, yaw = t, frames.yaw_ned_to_enu(heading)
            q = np.column_stack((np.cos(yaw / 2), np.zeros((len(t), 2)), np.sin(yaw / 2)))
        pose_send(self.rec, pose, time_columns(t), p, _at(ta, q, t))()
        av = self.get("vehicle_angular_velocity" + suffix)
        if av is not None and self.has(av, "vehicle_angular_velocity" + suffix, "xyz"):
            tw = _time(self.log, av)
            self.scalar(f"{prefix}/body_rates", tw, frames.rates_frd_to_flu(vector(av, "xyz", 3)))
            if estimate and "xyz_derivative[0]" in av:   # PX4 >= 1.12
                self.scalar(f"{prefix}/body_acceleration", tw,
                            frames.rates_frd_to_flu(vector(av, "xyz_derivative", 3)))
        return t, p

    def setpoints(self) -> None:
        name = "vehicle_local_position_setpoint"
        sp = self.get(name)
        if sp is not None and self.has(sp, name, "x", "y", "z"):
            t = _time(self.log, sp)
            p = frames.vec_ned_to_enu(columns(sp, "x", "y", "z"))
            self.scalar("reference/position", t, p)
            if self.has(sp, name, "vx", "vy", "vz"):
                self.scalar("reference/velocity", t, frames.vec_ned_to_enu(columns(sp, "vx", "vy", "vz")))
            if self.has(sp, name, "acceleration"):
                self.scalar("reference/acceleration", t, frames.vec_ned_to_enu(vector(sp, "acceleration", 3)))
            if self.has(sp, name, "yaw", "yawspeed"):
                yaw = frames.yaw_ned_to_enu(sp["yaw"].astype(float))
                self.scalar("reference/yaw", t, np.column_stack((yaw, -sp["yawspeed"].astype(float),
                                                                 np.full(len(t), np.nan))))
            self.rec.send_columns(DESIRED, indexes=time_columns(t), columns=rr.Points3D.columns(positions=p))
        ts = self.get("trajectory_setpoint")
        if ts is not None and "jerk[0]" in ts:
            self.scalar("reference/jerk", _time(self.log, ts), frames.vec_ned_to_enu(vector(ts, "jerk", 3)))
        att = self.get("vehicle_attitude_setpoint")
        if att is not None and self.has(att, "vehicle_attitude_setpoint", "q_d"):
            t, q = _time(self.log, att), frames.quat_ned_frd_to_enu_flu(vector(att, "q_d", 4))
            self.scalar("command/attitude_sp", t, q)
            e = euler_zyx(q)   # Fig. 1's desired roll and pitch panels
            self.scalar("controller/phi_d", t, e[:, :1])
            self.scalar("controller/theta_d", t, e[:, 1:2])
        rates = self.get("vehicle_rates_setpoint")
        if rates is not None and self.has(rates, "vehicle_rates_setpoint", "roll", "pitch", "yaw"):
            self.scalar("command/rates_sp", _time(self.log, rates),
                        frames.rates_frd_to_flu(columns(rates, "roll", "pitch", "yaw")))

    def battery(self) -> None:
        """battery_status (PX4's, or this project's export) as plant/battery: V, A, mAh, remaining [0, 1]."""
        bat = self.get("battery_status")
        if bat is not None and self.has(bat, "battery_status", "voltage_v", "current_a", "discharged_mah", "remaining"):
            self.scalar(PLANT_BATTERY.path, _time(self.log, bat),
                        columns(bat, "voltage_v", "current_a", "discharged_mah", "remaining"))

    def status(self) -> None:
        st = self.get("vehicle_status")
        if st is None or not self.has(st, "vehicle_status", "arming_state", "nav_state"):
            return
        last = None
        for t, arming, nav in zip(_time(self.log, st), st["arming_state"], st["nav_state"]):
            if last is None or nav != last[1]:
                self._text(PLANT_EVENTS, t, f"mode {tp.MODE_BY_NAV_STATE.get(int(nav), f'nav_state {nav}')}")
            if last is None or arming != last[0]:
                self._text(PLANT_EVENTS, t, "armed" if arming == tp.ARMING_STATE_ARMED else "disarmed")
            last = (arming, nav)

    def messages(self) -> None:
        for m in self.log.logged_messages:
            t = (int(m.timestamp) - int(self.log.start_timestamp)) / 1e6
            self._text(STATUSTEXT, max(t, 0.0), m.message, _LEVELS.get(m.log_level_str(), "INFO"))
        params = self.log.initial_parameters
        lines = [f"# PX4 parameters of {self.path.name} ({len(params)})", "", "| parameter | value |", "|---|---|"]
        lines += [f"| {name} | {value:g} |" for name, value in sorted(params.items())]
        self.rec.log(PLANT_PARAMETERS, rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)

    def _text(self, entity: str, t: float, text: str, level: str = "INFO") -> None:
        self.rec.set_time(SIM_TIMELINE, duration=float(t))
        self.rec.log(entity, rr.TextLog(text, level=level))


def import_ulog(ulg: str | os.PathLike, out: str | os.PathLike) -> str:
    """Convert `ulg` into the recording `out` (.rrd); a one-line summary. UlogError (one line) when the file is
    not a ULog, is damaged, truncated or has no vehicle_local_position; OutputFileError for an `out` that must not
    be replaced. `out` appears only complete (module docstring)."""
    ulg, out = Path(ulg), Path(out)
    check_output(out, "-o")
    log = open_ulog(ulg)
    topic(log, ulg, REQUIRED)           # the one topic without which there is nothing to show
    staged = staging_path(out)
    try:
        imp, t = _write(log, ulg, staged)
        problem = verify(staged)
        if problem:
            raise UlogError(f"{ulg}: rerun rrd verify refused the import: {problem}")
        replace_checked(staged, out, "-o")
    finally:
        with contextlib.suppress(OSError):
            staged.unlink()
    wanted = [t.name for t in tp.FLIGHT_TOPICS if t.name not in ("sensor_combined", "vehicle_thrust_setpoint",
                                                                 "vehicle_torque_setpoint", "actuator_motors")]
    absent = [name for name in wanted if name not in imp.imported]
    others = sorted({f"{d.name}[{d.multi_id}]" for d in log.data_list if d.multi_id and d.name in imp.imported})
    return (f"import-ulog: {out} from {ulg.name}: {len(imp.imported)} topics, {len(t)} positions over "
            f"{t[-1] - t[0]:.1f} s, {len(log.logged_messages)} messages, {len(log.initial_parameters)} parameters"
            + (f"; not in the log: {', '.join(absent)}" if absent else "")
            + (f"; skipped, not in this release: {', '.join(imp.skipped)}" if imp.skipped else "")
            + (f"; other instances not imported: {', '.join(others)}" if others else "")
            + (f"; {len(log.dropouts)} dropouts ({sum(d.duration for d in log.dropouts) / 1e3:.2f} s)"
               if getattr(log, "dropouts", None) else ""))


def _write(log, ulg: Path, path: Path):
    """The recording of `log` at `path`: (the importer, the estimate's times)."""
    rec = open_stream(uuid.uuid4().hex, path, blueprint=default_blueprint())
    try:
        log_series_names(rec, PLANT_CHANNELS + APP_CHANNELS + (PLANT_EULER, PLANT_BATTERY))
        log_desired_styles(rec)
        rec.log(ESTIMATE_AXES, rr.TransformAxes3D(0.25), static=True)
        imp = _Importer(log, ulg, rec)
        t, p = imp.state()
        truth = imp.state("_groundtruth", "plant", VEHICLE)
        t_path, p_path = truth or (t, p)       # a real flight has no truth: the flown path is the estimate's
        rec.send_columns(FLOWN_PATH, indexes=time_columns(t_path), columns=rr.Points3D.columns(positions=p_path))
        imp.setpoints()
        imp.battery()
        imp.status()
        imp.messages()
        rec.flush()
    finally:
        rec.disconnect()
    return imp, t
