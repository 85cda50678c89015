"""A MAVLink flight (`offboard demo --log`, app and sitl-plant processes in lockstep) is one recording."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from offboard.logs.rrd import timed_rows, verify
from sitl_plant.vehicle.recording import APP_ONLY_RATE, PLANT_RATE, SIGNAL_RATE, TICK_RATE, entity_table

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 1.0
DT = 0.004


def _plant_logs() -> bool:
    out = subprocess.run([sys.executable, "-m", "sitl_plant", "--help"], cwd=ROOT, capture_output=True, text=True)
    return "--recording-id" in out.stdout


pytestmark = pytest.mark.skipif(not _plant_logs(), reason="sitl-plant has no --log / --recording-id yet")


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("mavlink") / "flight.rrd"
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "demo", "--duration", str(DURATION_S),
                          "--app-port", "0", "--plant-port", "0", "--gcs-port", "0", "--log", str(path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    return path, out.stdout


def test_the_flight_leaves_one_merged_recording_that_verifies(flight):
    path, stdout = flight
    assert re.search(r"recording \w+: .*flight\.rrd \(\d+ control steps; plant part complete \(merged\)\)", stdout)
    assert sorted(p.name for p in path.parent.iterdir()) == ["flight.rrd"]
    assert verify(path) is None


def test_both_sides_have_every_documented_entity_at_their_rate(flight):
    path, stdout = flight
    steps = int(re.search(r"timing: (\d+) control steps", stdout).group(1))          # every lockstep period
    takeoff_s = float(re.search(r"take-off: ([\d.]+) s", stdout).group(1))
    rows = timed_rows(path)
    app_rows = rows["/estimate/position"]           # the steps with a controller command: flown and landing
    assert round((takeoff_s + DURATION_S) / DT) <= app_rows < steps
    for entity, *_, rate, _ in entity_table():
        if rate == PLANT_RATE:
            assert rows.get("/" + entity) == steps, entity
        elif rate in (TICK_RATE, APP_ONLY_RATE, SIGNAL_RATE):
            assert rows.get("/" + entity) == app_rows, entity
    assert rows["/plant/events"] >= 3 and rows["/app/events"] >= 3 and rows["/link/statustext"] >= 1
    assert rows["/world/takeoff"] == rows["/world/landing"] == 1
