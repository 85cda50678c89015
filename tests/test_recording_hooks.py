"""The app hook (FlightRecorder) and the plant hook (PlantRecorder) on an in-process loop, merged into one file."""
from __future__ import annotations

import numpy as np
import pytest
from rerun.chunk import RrdReader

from offboard.controllers.amrise import AdaptiveMrise
from offboard.controllers.gains import load_gains
from offboard.controllers.base import Controller
from offboard.controllers.registry import make_controller
from offboard.logs.recorder import FlightRecorder, sample_path
from offboard.logs.rrd import timed_rows, verify
from offboard.sim.sensors import SensorConfig, Sensors
from offboard.sim.simulate import initial_state
from offboard.trajectories.analytic import Helix
from sitl_plant.model import Plant
from sitl_plant.recording import PlantRecorder
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.recording import (APP_ONLY_RATE, FLUSH_ROWS, PLANT_RATE, SIGNAL_RATE, TICK_RATE, RecordingError,
                                          entity_table)

TICKS = FLUSH_ROWS + 60        # one block sent entity by entity during the flight, the rest at close
DT = 0.004


class WithoutRawRow(Controller):
    """A controller's signals without its raw row: the recorder's signals() path, as for a law that declares none."""

    def __init__(self, controller: Controller) -> None:
        self.name, self._controller = controller.name, controller

    def signals(self):
        return self._controller.signals()


def fly(folder, ticks=TICKS, plant_log=True, rate_hz=None, signals_dict=False, controller=None):
    """A 250 Hz in-process flight with both hooks, as the app and the plant server call them: the controller and a
    link statistics callable (with `signals_dict`, a controller that declares no raw signal row, so the recorder
    reads its signals() dict, and the link dict of each step); with `rate_hz` both log at that rate. The log has (position, thrust, signals()) per step.
    `controller` replaces the adaptive MRISE (on a mass-scaled model) flown otherwise."""
    params = load_vehicle("os4")
    traj = Helix(centre_enu=(0.0, 0.0, 2.0))
    ctl = controller or AdaptiveMrise(params.scaled(mass=0.1), load_gains("amrise"))
    ref = traj.sample(0.0)
    plant = Plant(params, x0=initial_state([params], ref, "on_trajectory"), ground=False)
    sensors = Sensors(SensorConfig(), 1)
    est = sensors.reset(plant)
    ctl.reset(1, 0.0, est, ref)
    app = FlightRecorder(folder / "flight.rrd", desired_path_enu=sample_path(traj, ticks * DT), rate_hz=rate_hz)
    args = app.plant_args()
    plant_rec = PlantRecorder.open(args[args.index("--log") + 1], args[args.index("--recording-id") + 1], params,
                                   rate_hz=rate_hz or 250.0) if plant_log else None
    link = {"messages_received": 0.0, "messages_sent": 0.0, "latency_s": 1e-4}
    log = []
    for k in range(ticks):
        t = k * DT
        if k:
            ref, est = traj.sample(t), sensors.measure(plant, DT)
        cmd = ctl.update(t, est, ref)
        link["messages_received"] += 3.0
        link["messages_sent"] += 1.0
        if signals_dict:
            app.on_tick(t, est, ref, cmd, WithoutRawRow(ctl), link)
        else:
            app.on_tick(t, est, ref, cmd, ctl, lambda: link)
        log.append((est.p_enu[0].copy(), cmd.thrust_n[0], ctl.signals()))
        if k == 10:
            app.on_event("offboard engaged")
            app.on_statustext("Takeoff detected", "INFO")
            if plant_rec:
                plant_rec.on_event(t, "armed", "INFO")
        plant.step(cmd.motor_speed_cmd_rad_s, 4)
        if plant_rec:
            plant_rec.on_step(plant.t, plant)
            plant_rec.on_step(plant.t, plant)   # a second call in the same period is skipped
    if plant_rec:
        plant_rec.close()
    return app.close(), log


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    folder = tmp_path_factory.mktemp("flight")
    summary, log = fly(folder)
    return folder, summary, log


def _scalars(path, entity) -> np.ndarray:
    chunks = [c for c in RrdReader(path).store().stream().to_chunks()
              if c.entity_path == "/" + entity and not c.is_static]
    return np.concatenate([np.array(c.to_record_batch().column("Scalars:scalars").to_pylist()) for c in chunks])


def test_close_merges_both_parts_into_one_complete_recording(flight):
    folder, summary, _ = flight
    assert summary.plant_part == "complete (merged)" and summary.app_rows == TICKS
    assert sorted(p.name for p in folder.iterdir()) == ["flight.rrd"]
    assert verify(folder / "flight.rrd") is None
    reader = RrdReader(folder / "flight.rrd")
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [("mrise-offboard",
                                                                                 summary.recording_id)]
    assert len(reader.blueprints()) == 1


def test_every_documented_entity_has_one_row_per_step(flight):
    folder, _, _ = flight
    rows = timed_rows(folder / "flight.rrd")
    per_step = {PLANT_RATE, TICK_RATE, SIGNAL_RATE, APP_ONLY_RATE}
    for entity, *_, rate, _ in entity_table():
        if rate in per_step and not entity.startswith(("link/lost", "link/signature", "link/loop", "link/deadline")):
            assert rows.get("/" + entity) == TICKS, entity
    for entity in ("link/lost", "link/loop_compute_s"):      # keys the app did not pass are not logged
        assert "/" + entity not in rows
    assert rows["/app/events"] == rows["/link/statustext"] == rows["/plant/events"] == 1
    assert set(rows) - {"/" + e for e, *_ in entity_table()} == set(), "every logged entity is in the docs table"


def _assert_signals_logged(path, log):
    """Every controller/<key> row holds that step's signals()[key] (flags as 0/1)."""
    for key in log[0][2]:
        expected = np.array([np.reshape(sig[key][0], -1) for _, _, sig in log], dtype=float)
        np.testing.assert_array_equal(_scalars(path, f"controller/{key}"), expected, err_msg=key)


def test_rows_hold_the_values_of_each_tick(flight):
    folder, _, log = flight
    path = folder / "flight.rrd"
    np.testing.assert_array_equal(_scalars(path, "estimate/position"), np.array([p for p, _, _ in log]))
    np.testing.assert_array_equal(_scalars(path, "command/thrust")[:, 0], np.array([f for _, f, _ in log]))
    _assert_signals_logged(path, log)
    rx = _scalars(path, "link/rx_per_s")[:, 0]
    assert np.isnan(rx[0]) and np.allclose(rx[1:], 3.0 / DT)   # 3 messages per 4 ms step, across the flush
    truth = _scalars(path, "plant/position")
    assert truth.shape == (TICKS, 3) and np.all(np.abs(truth - np.array([p for p, _, _ in log])) < 0.05)


def test_without_a_plant_part_the_app_side_is_complete_and_says_so(tmp_path):
    summary, log = fly(tmp_path, ticks=30, plant_log=False, signals_dict=True)
    assert summary.plant_part == "missing" and summary.app_rows == 30
    assert verify(tmp_path / "flight.rrd") is None
    assert "/plant/position" not in timed_rows(tmp_path / "flight.rrd")
    _assert_signals_logged(tmp_path / "flight.rrd", log)          # signals() dicts: the same rows as the raw row
    assert _scalars(tmp_path / "flight.rrd", "link/latency_s")[0, 0] == 1e-4


def test_at_a_lower_rate_both_sides_log_the_same_steps_and_call_the_callables_only_then(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(AdaptiveMrise, "signal_row", lambda self, row, orig=AdaptiveMrise.signal_row: calls.append(1)
                        or orig(self, row))
    summary, _ = fly(tmp_path, ticks=100, rate_hz=125.0)
    rows = timed_rows(tmp_path / "flight.rrd")
    assert summary.app_rows == rows["/controller/xi1"] == rows["/link/latency_s"] == len(calls) == 50
    assert rows["/plant/position"] == 51      # the plant logs after each step: t = 0.004 (period 0) ... 0.4


def test_the_plant_args_name_the_part_the_app_merges(tmp_path):
    app = FlightRecorder(tmp_path / "f.rrd", recording_id="abc", rate_hz=125.0)
    assert app.plant_args() == ["--recording-id", "abc", "--log", str(tmp_path / "f.plant.rrd"), "--log-rate", "125"]
    app.close()


def test_bad_options_are_one_line_errors(tmp_path):
    with pytest.raises(RecordingError, match=r"^--log .*/missing/f\.rrd: directory .* does not exist"):
        FlightRecorder(tmp_path / "missing" / "f.rrd")
    with pytest.raises(RecordingError, match=r"^--log .*f\.txt: expected a file name ending in \.rrd$"):
        FlightRecorder(tmp_path / "f.txt")
    with pytest.raises(RecordingError, match=r"^--recording-id: expected a non-empty string"):
        PlantRecorder.open(tmp_path / "p.rrd", "", load_vehicle("os4"))
    with pytest.raises(RecordingError, match=r"^--log-rate: must be a positive number of Hz"):
        PlantRecorder.open(tmp_path / "p.rrd", "id", load_vehicle("os4"), rate_hz=0.0)
    with pytest.raises(RecordingError, match=r"^--log-rate: must be a positive number of Hz"):
        FlightRecorder(tmp_path / "f.rrd", rate_hz=-1.0)


def test_spawn_without_a_display_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RecordingError, match=r"^--spawn: no display"):
        FlightRecorder(tmp_path / "f.rrd", spawn=True)


@pytest.mark.parametrize("name, raw_row", [("se3", True), ("se3i", True), ("px4", False)])
def test_a_baselines_signals_are_logged_with_or_without_a_raw_row(tmp_path, name, raw_row):
    # px4: `Controller.signal_layout()` is None (the protocol's default), the hook calls `signals` instead; the SE(3)
    # laws have a raw row (outputs and integrators), sliced into the same signals.
    controller = make_controller(name, load_vehicle("os4"))
    assert (controller.signal_layout() is not None) == raw_row
    summary, log = fly(tmp_path, ticks=30, plant_log=False, controller=controller)
    assert summary.app_rows == 30
    _assert_signals_logged(tmp_path / "flight.rrd", log)


def test_the_apps_row_is_laid_out_from_its_channel_tables():
    from offboard.logs import recorder
    from sitl_plant.vehicle.recording import COMMAND_CHANNELS, ESTIMATE_CHANNELS, REFERENCE_CHANNELS
    widths = [sum(ch.width for ch in group) for group in (ESTIMATE_CHANNELS, REFERENCE_CHANNELS, COMMAND_CHANNELS)]
    assert [recorder._EST.stop - recorder._EST.start, recorder._REF.stop - recorder._REF.start,
            recorder._CMD.stop - recorder._CMD.start] == widths
    assert recorder._SIG == sum(widths) == recorder._CMD.stop
    assert (recorder._EST.stop, recorder._REF.stop) == (recorder._REF.start, recorder._CMD.start)
