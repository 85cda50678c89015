"""A flight whose plant (or app) process is killed still leaves a recording `rerun rrd verify` accepts."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

from offboard.logs.recorder import FlightRecorder
from offboard.logs.rrd import merge_parts, timed_rows, verify

ROOT = Path(__file__).resolve().parents[1]
FLUSHED = 400   # rows the child has sent and flushed to its file before it says so

# A writer that logs for ever (bounded) and says "flushed" once FLUSHED rows are on disk; the test kills it then.
CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from sitl_plant.model import Plant, hover_state
    from sitl_plant.vehicle.params import load_vehicle
    from sitl_plant.recording import PlantRecorder
    side, path, recording_id = sys.argv[1:4]
    params = load_vehicle("os4")
    plant = Plant(params, x0=hover_state(params), ground=False)
    u = np.full(4, params.hover_motor_speed_rad_s)
    if side == "plant":
        rec = PlantRecorder.open(path, recording_id, params)
        log = lambda k: rec.on_step(plant.t, plant)
    else:
        from offboard.controllers.amrise import AdaptiveMrise
        from offboard.controllers.gains import load_gains
        from offboard.logs.recorder import FlightRecorder
        from offboard.sim.sensors import SensorConfig, Sensors
        from offboard.trajectories.analytic import Hover
        rec = FlightRecorder(path, recording_id=recording_id)
        traj, sensors = Hover((0.0, 0.0, 1.0)), Sensors(SensorConfig(), 1)
        ctl = AdaptiveMrise(params, load_gains("amrise"))
        est, ref = sensors.reset(plant), traj.sample(0.0)
        ctl.reset(1, 0.0, est, ref)
        def log(k):
            est = sensors.measure(plant, 0.004)
            rec.on_tick(plant.t, est, ref, ctl.update(plant.t, est, ref), ctl)
    for k in range(1_000_000):
        plant.step(u, 4)
        log(k)
        if k + 1 == FLUSHED:
            rec.flush()
            rec.rec.flush()
            print("flushed", flush=True)
""").replace("FLUSHED", str(FLUSHED))


def _kill_after_flush(side: str, path: Path, recording_id: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, "-c", CHILD, side, str(path), recording_id], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "flushed"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL


def test_a_killed_plant_leaves_a_partial_part_and_the_merged_file_verifies(tmp_path):
    app = FlightRecorder(tmp_path / "flight.rrd")
    plant_part = tmp_path / "flight.plant.rrd"
    _kill_after_flush("plant", plant_part, app.recording_id)
    assert verify(plant_part) is not None                     # no footer: the writer never closed
    assert verify(plant_part, footers=False) is None          # ... but every message in it is readable
    summary = app.close()
    assert summary.plant_part.startswith("partial (") and f"plant rows for 0 control steps" in summary.plant_part
    assert verify(tmp_path / "flight.rrd") is None
    assert timed_rows(tmp_path / "flight.rrd")["/plant/position"] >= FLUSHED
    assert plant_part.exists() and (tmp_path / "flight.app.rrd").exists(), "partial: both parts are kept"
    assert "rerun rrd merge" in summary.plant_part


def test_parts_of_a_killed_app_merge_into_a_valid_file_even_if_cut_mid_message(tmp_path):
    app_part, plant_part = tmp_path / "flight.app.rrd", tmp_path / "flight.plant.rrd"
    _kill_after_flush("app", tmp_path / "flight.rrd", "rec-1")     # FlightRecorder writes <log>.app.rrd
    _kill_after_flush("plant", plant_part, "rec-1")
    cut = tmp_path / "cut.plant.rrd"                               # a kill in the middle of a write
    cut.write_bytes(plant_part.read_bytes()[:-7])
    for plant in (plant_part, cut):
        merge_parts([app_part, plant], tmp_path / "flight.rrd")
        assert verify(tmp_path / "flight.rrd") is None
        rows = timed_rows(tmp_path / "flight.rrd")
        assert rows["/estimate/position"] >= FLUSHED and rows["/plant/position"] > 0
