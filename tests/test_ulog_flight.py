"""A MAVLink flight written as a PX4 ULog (`offboard demo --ulog`), parsed back with pyulog (PX4's own parser):
every topic present, timestamps monotonic, values equal to the flight's merged rerun recording, and the ULog
imported back (`offboard import-ulog`) into a recording that `rerun rrd verify` accepts."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from pyulog import ULog
from rerun.chunk import RrdReader

from mavlink_bridge import frames
from offboard.logs.rrd import verify
from offboard.logs.ulog.topics import FLIGHT_TOPICS, NAV_STATE_BY_LABEL
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
F32 = dict(rtol=2e-7, atol=2e-7)    # ULog floats are float32, as PX4's


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ulog")
    ulg = folder / "flight.ulg"
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "demo", "--duration", "1", "--app-port", "0",
                          "--plant-port", "0", "--gcs-port", "0", "--ulog", str(ulg)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return ulg, folder / "flight.rrd", out.stdout


def _rrd(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(sim_time [us], values) of a Scalars entity, read with rerun's chunk API (independently of the export)."""
    t, v = [], []
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path == "/" + entity and not chunk.is_static:
            rb = chunk.to_record_batch()
            t.append((rb.column("sim_time").cast(pa.int64()).to_numpy() + 500) // 1000)   # ns -> nearest us
            v.append(np.array(rb.column("Scalars:scalars").to_pylist()))
    t, v = np.concatenate(t), np.concatenate(v)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _field(ulog: ULog, topic: str, name: str, n: int = 0) -> np.ndarray:
    data = ulog.get_dataset(topic).data
    return np.column_stack([data[f"{name}[{i}]"] for i in range(n)]) if n else data[name]


_topic_field = _field


def test_the_flight_writes_the_ulog_and_its_recording(flight):
    ulg, rrd, stdout = flight
    assert re.search(r"ulog: .*flight\.ulg \(16 topics, \d+ samples, \d+ log messages; the landing's [\d.]+ s "
                     r"to the disarm from the plant's state\)", stdout)
    assert sorted(p.name for p in ulg.parent.iterdir()) == ["flight.rrd", "flight.ulg"]
    assert verify(rrd) is None


def test_every_topic_is_present_with_monotonic_timestamps(flight):
    ulog = ULog(str(flight[0]))
    assert not ulog.file_corruption
    names = {d.name for d in ulog.data_list}
    assert names == {t.name for t in FLIGHT_TOPICS}
    for d in ulog.data_list:
        ts = d.data["timestamp"].astype(np.int64)
        assert len(ts) >= 2 and np.all(np.diff(ts) >= 0), d.name
        assert set(d.data) == {f"{name}[{i}]" if n else name for _, name, n in
                               next(t for t in FLIGHT_TOPICS if t.name == d.name).fields
                               for i in (range(n) if n else [0])}, d.name


def test_values_equal_the_recordings_in_px4_frames(flight):
    ulg, rrd, _ = flight
    ulog = ULog(str(ulg))
    t, p_enu = _rrd(rrd, "estimate/position")
    k = len(t)                          # the control steps' rows; the landing after them: test_the_landing_...

    def _field(ulog, topic, name, n=0):
        return _topic_field(ulog, topic, name, n)[:k]
    np.testing.assert_array_equal(_field(ulog, "vehicle_local_position", "timestamp"), t)
    lp = np.column_stack([_field(ulog, "vehicle_local_position", a) for a in "xyz"])
    np.testing.assert_allclose(lp, frames.vec_enu_to_ned(p_enu), **F32)
    np.testing.assert_allclose(lp[:, 2], -p_enu[:, 2], **F32)            # NED: down is +z
    _, q = _rrd(rrd, "estimate/quaternion")
    np.testing.assert_allclose(_field(ulog, "vehicle_attitude", "q", 4), frames.quat_enu_flu_to_ned_frd(q), **F32)
    _, w = _rrd(rrd, "estimate/body_rates")
    np.testing.assert_allclose(_field(ulog, "vehicle_angular_velocity", "xyz", 3), frames.rates_flu_to_frd(w),
                               **F32)
    _, ref = _rrd(rrd, "reference/position")
    np.testing.assert_allclose(_field(ulog, "trajectory_setpoint", "position", 3), frames.vec_enu_to_ned(ref),
                               **F32)
    np.testing.assert_allclose(np.column_stack([_field(ulog, "vehicle_local_position_setpoint", a)
                                                for a in "xyz"]), frames.vec_enu_to_ned(ref), **F32)
    _, q_sp = _rrd(rrd, "command/attitude_sp")
    np.testing.assert_allclose(_field(ulog, "vehicle_attitude_setpoint", "q_d", 4),
                               frames.quat_enu_flu_to_ned_frd(q_sp), **F32)
    yaw_sp = np.arctan2(2 * (q_sp[:, 0] * q_sp[:, 3] + q_sp[:, 1] * q_sp[:, 2]), 1 - 2 * (q_sp[:, 2]**2 + q_sp[:, 3]**2))
    np.testing.assert_allclose(_field(ulog, "vehicle_attitude_setpoint", "yaw_body"), frames.yaw_enu_to_ned(yaw_sp),
                               atol=1e-5)
    _, rates = _rrd(rrd, "command/rates_sp")
    np.testing.assert_allclose(np.column_stack([_field(ulog, "vehicle_rates_setpoint", a)
                                                for a in ("roll", "pitch", "yaw")]), frames.rates_flu_to_frd(rates),
                               **F32)
    _, u = _rrd(rrd, "command/motor_speed")
    nominal = load_vehicle("os4")
    motors = _field(ulog, "actuator_motors", "control", 12)
    np.testing.assert_allclose(motors[:, :4], u / nominal.motor_speed_max_rad_s, **F32)
    assert np.all(np.isnan(motors[:, 4:]))
    c = Mixer(nominal).realised_normalised(u)
    np.testing.assert_allclose(_field(ulog, "vehicle_thrust_setpoint", "xyz", 3)[:, 2], -c[:, 3], **F32)
    np.testing.assert_allclose(_field(ulog, "vehicle_torque_setpoint", "xyz", 3), frames.vec_flu_to_frd(c[:, :3]),
                               **F32)
    hover = -_field(ulog, "sensor_combined", "accelerometer_m_s2", 3)[:, 2]
    assert 9.0 < np.median(hover) < 10.6                                   # FRD specific force at hover: -g on z


def test_the_landing_is_logged_to_the_disarm_from_the_plants_state(flight):
    """PX4 logs from arming to disarm: after the app's last control step the vehicle's own Land brings it down, and
    the estimate topics go on from the plant's state (its estimator's: it sends the true state) to the disarm; the
    setpoint topics go on with NaN (PX4's Land set them, not the app); actuator_motors from the on-board outputs."""
    ulg, rrd, _ = flight
    ulog = ULog(str(ulg))
    t_app, _ = _rrd(rrd, "estimate/position")
    t_plant, p = _rrd(rrd, "plant/position")
    disarm = next(m.timestamp for m in ulog.logged_messages if "Disarmed by" in m.message)
    ts = _field(ulog, "vehicle_local_position", "timestamp").astype(np.int64)
    landing = ts > t_app[-1]
    assert landing.sum() > 250 and ts[-1] == max(t for t in t_plant if t <= disarm)     # seconds of landing, to it
    lp = np.column_stack([_field(ulog, "vehicle_local_position", a) for a in "xyz"])[landing]
    truth = dict(zip(t_plant, frames.vec_enu_to_ned(p)))
    np.testing.assert_allclose(lp, np.array([truth[t] for t in ts[landing]]), **F32)
    assert lp[0, 2] < -0.3 and lp[-1, 2] == 0.0                                            # from the air to the ground
    for topic in ("vehicle_attitude", "vehicle_angular_velocity", "sensor_combined", "actuator_motors"):
        assert _field(ulog, topic, "timestamp")[-1] > t_app[-1] + 1e6, topic
    sp = _field(ulog, "trajectory_setpoint", "position", 3)
    sp_t = _field(ulog, "trajectory_setpoint", "timestamp")
    assert np.isnan(sp[sp_t > t_app[-1]]).all() and np.isfinite(sp[sp_t <= t_app[-1]]).all()
    status = ulog.get_dataset("vehicle_status").data
    assert status["arming_state"][-1] == 1 and status["timestamp"][-1] == disarm            # disarmed at the end


def test_ground_truth_is_the_plants_part(flight):
    ulg, rrd, _ = flight
    ulog = ULog(str(ulg))
    t, p = _rrd(rrd, "plant/position")
    np.testing.assert_array_equal(_field(ulog, "vehicle_local_position_groundtruth", "timestamp"), t)
    np.testing.assert_allclose(np.column_stack([_field(ulog, "vehicle_local_position_groundtruth", a)
                                                for a in "xyz"]), frames.vec_enu_to_ned(p), **F32)
    _, q = _rrd(rrd, "plant/quaternion")
    np.testing.assert_allclose(_field(ulog, "vehicle_attitude_groundtruth", "q", 4),
                               frames.quat_enu_flu_to_ned_frd(q), **F32)
    _, w = _rrd(rrd, "plant/body_rates")
    np.testing.assert_allclose(_field(ulog, "vehicle_angular_velocity_groundtruth", "xyz", 3),
                               frames.rates_flu_to_frd(w), **F32)


def test_battery_status_is_the_plants_battery(flight):
    ulg, rrd, _ = flight
    ulog = ULog(str(ulg))
    t, b = _rrd(rrd, "plant/battery")
    np.testing.assert_array_equal(_field(ulog, "battery_status", "timestamp"), t)
    fields = np.column_stack([_field(ulog, "battery_status", n) for n in ("voltage_v", "current_a", "discharged_mah",
                                                                           "remaining")])
    np.testing.assert_allclose(fields, b, **F32)
    assert np.all(_field(ulog, "battery_status", "connected") == 1)
    assert 10.5 < fields[:, 0].min() < fields[:, 0].max() < 12.2 and fields[-1, 2] > 0.0    # 3S, charge drawn
    assert np.all(np.diff(fields[:, 2]) >= 0) and fields[:, 1].max() > 2.0


def test_status_messages_and_parameters(flight):
    ulog = ULog(str(flight[0]))
    status = ulog.get_dataset("vehicle_status").data
    assert NAV_STATE_BY_LABEL["OFFBOARD"] in status["nav_state"] and NAV_STATE_BY_LABEL["AUTO.LAND"] in \
        status["nav_state"]
    assert list(status["arming_state"][[0, -1]]) == [1, 1] and 2 in status["arming_state"]   # disarmed, armed
    texts = [m.message for m in ulog.logged_messages]
    assert "Takeoff detected" in texts and any(t.startswith("offboard: ") for t in texts)
    stamps = [m.timestamp for m in ulog.logged_messages]
    assert stamps == sorted(stamps)
    assert ulog.initial_parameters["mass_kg"] == pytest.approx(load_vehicle("os4").mass_kg)
    assert ulog.msg_info_dict["sys_name"] == "mrise-offboard"
    # the vehicle's PX4 parameters at arming, with PX4's types (pyulog reads int32_t as int)
    params = ulog.initial_parameters
    assert params["MPC_XY_CRUISE"] == pytest.approx(5.0) and params["RTL_RETURN_ALT"] == pytest.approx(60.0)
    assert params["COM_OBL_RC_ACT"] == 4 and isinstance(params["COM_OBL_RC_ACT"], int)
    assert params["MAV_SYS_ID"] == 1 and len([n for n in params if n.isupper()]) >= 69


def test_log_messages_at_their_true_times(flight):
    """Messages before the first control step (the link set-up) and after the last one (the landing, the disarm)
    carry the vehicle's time at which they came, not 0 and not the last step's time."""
    ulg, rrd, _ = flight
    ulog = ULog(str(ulg))
    t_app, _ = _rrd(rrd, "estimate/position")
    msgs = {m.message: m.timestamp for m in ulog.logged_messages}
    landing_detected = msgs["Landing detected"]                          # the plant's, stamped by the plant
    assert landing_detected > t_app[-1] + 1e5
    seen = msgs["offboard: vehicle: Landing detected"]                    # the app's, as it arrived
    assert abs(seen - landing_detected) < 0.1e6                          # not up to seconds early
    assert msgs["offboard: disarm accepted"] > landing_detected
    armed = msgs["offboard: armed"]
    assert 0 < armed <= t_app[0] + 0.1e6


def test_the_ulog_imports_back_onto_the_same_entities(flight, tmp_path):
    ulg, rrd, _ = flight
    out = tmp_path / "back.rrd"
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "import-ulog", str(ulg), "-o", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "not in the log" not in res.stdout
    assert verify(out) is None
    for entity in ("estimate/position", "plant/position", "reference/position", "plant/battery"):
        t0, v0 = _rrd(rrd, entity)
        t1, v1 = _rrd(out, entity)
        if entity.startswith(("estimate", "reference")):   # the ULog goes on through the landing, to the disarm
            assert len(t1) > len(t0)
            t1, v1 = t1[:len(t0)], v1[:len(t0)]
        np.testing.assert_array_equal(t1, t0)
        np.testing.assert_allclose(v1, v0, rtol=1e-6, atol=1e-6)


def _plant_pids(folder: Path) -> list[int]:
    """The sitl_plant process whose command line names `folder` (its --log part is there)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if b"sitl_plant" in cmd and str(folder).encode() in cmd:
                pids.append(int(entry.name))
    return pids


def _demo_until_tracking(ulg: Path) -> tuple[subprocess.Popen, str]:
    """`offboard demo --ulog` started and read up to the start of its trajectory phase."""
    app = subprocess.Popen([sys.executable, "-m", "offboard.cli", "demo", "--duration", "20", "--app-port", "0",
                            "--plant-port", "0", "--gcs-port", "0", "--ulog", str(ulg)], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in app.stdout:
        lines.append(line)
        if "track: t = " in line:
            break
    return app, "".join(lines)


@pytest.mark.parametrize("victim, code, part", [("plant", 5, "plant part partial"),
                                                ("app", 130, "plant part complete (merged)")])
def test_a_killed_plant_or_ctrl_c_still_leaves_a_valid_ulog(tmp_path, victim, code, part):
    """SIGKILL the plant mid-flight: the app loses it (exit 5) and merges what the plant's part holds; or Ctrl-C
    the app: it lands and disarms (exit 130). Either way the ULog made from the merged recording parses with every
    topic, and the ground truth ends no later than the estimate."""
    ulg = tmp_path / "flight.ulg"
    app, head = _demo_until_tracking(ulg)
    try:
        if victim == "plant":
            (pid,) = _plant_pids(tmp_path)
            os.kill(pid, signal.SIGKILL)
        else:
            app.send_signal(signal.SIGINT)
        rest = app.stdout.read()
        assert app.wait(timeout=120) == code, head + rest
    finally:
        if app.poll() is None:
            app.kill()
    assert part in rest and f"ulog: {ulg} (16 topics" in rest
    ulog = ULog(str(ulg))
    assert not ulog.file_corruption and {d.name for d in ulog.data_list} == {t.name for t in FLIGHT_TOPICS}
    truth = ulog.get_dataset("vehicle_local_position_groundtruth").data["timestamp"].astype(np.int64)
    est = ulog.get_dataset("vehicle_local_position").data["timestamp"].astype(np.int64)
    assert np.all(np.diff(truth) >= 0) and np.all(np.diff(est) >= 0)
    if victim == "plant":
        assert truth[-1] <= est[-1]                # the truth ends at the kill, the app went on a little


def test_scenarios_run_writes_a_ulog_per_run(tmp_path):
    scenario = tmp_path / "short.toml"
    scenario.write_text('name = "short"\ntrajectory = "hover:z=1"\nduration_s = 1.0\n\n[criteria]\n'
                        'land_and_disarm = true\n')
    out = tmp_path / "runs"
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "run", str(scenario), "--out", str(out),
                          "--ulog"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"scenarios: short: ulog: {out / 'short' / 'flight.ulg'} (16 topics" in res.stdout
    ulog = ULog(str(out / "short" / "flight.ulg"))
    assert {d.name for d in ulog.data_list} == {t.name for t in FLIGHT_TOPICS}
    refused = subprocess.run([sys.executable, "-m", "scenarios.cli", "run", str(scenario), "--out", str(out),
                              "--ulog", "--no-record"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--ulog is made from the recording" in refused.stderr


def test_a_recording_without_the_plants_part_gives_a_ulog_without_ground_truth(tmp_path):
    """`offboard --udp` against a vehicle that writes no part (PX4 itself): the app's rows only; vehicle_status
    then comes from the app's events."""
    from offboard.controllers.amrise import AdaptiveMrise
    from offboard.controllers.gains import load_gains
    from offboard.logs.recorder import FlightRecorder
    from offboard.logs.ulog.export import export_ulog
    from offboard.sim.sensors import SensorConfig, Sensors
    from offboard.trajectories.analytic import Hover
    from sitl_plant.model import Plant, hover_state

    params = load_vehicle("os4")
    plant = Plant(params, x0=hover_state(params), ground=False)
    rec = FlightRecorder(tmp_path / "app.rrd")
    traj, sensors = Hover((0.0, 0.0, 1.0)), Sensors(SensorConfig(), 1)
    ctl = AdaptiveMrise(params, load_gains("amrise"))
    est, ref = sensors.reset(plant), traj.sample(0.0)
    ctl.reset(1, 0.0, est, ref)
    u = np.full(4, params.hover_motor_speed_rad_s)
    for k in range(100):
        plant.step(u, 4)
        est = sensors.measure(plant, 0.004)
        rec.on_tick(plant.t, est, ref, ctl.update(plant.t, est, ref), ctl)
        if k == 10:
            rec.on_event("mode OFFBOARD")
            rec.on_event("armed")
    assert rec.close().plant_part == "missing"
    line = export_ulog(tmp_path / "app.rrd", tmp_path / "app.ulg", params)
    assert line.endswith("; no battery_status: the recording has no plant/battery; no *_groundtruth: the recording "
                         "has no plant part)") and "(12 topics" in line
    ulog = ULog(str(tmp_path / "app.ulg"))
    assert {d.name for d in ulog.data_list} == {t.name for t in FLIGHT_TOPICS
                                                if "groundtruth" not in t.name and t.name != "battery_status"}
    status = ulog.get_dataset("vehicle_status").data
    assert list(status["nav_state"]) == [4, 14, 14] and list(status["arming_state"]) == [1, 1, 2]
