"""A MAVLink flight (`offboard --udp`, `offboard.app.fly`) loads none of the plant's physics: the tracking metrics
live in offboard.metrics, the in-process closed loop is imported by `offboard simulate` only. Checked in a fresh
interpreter, as the command starts."""
from __future__ import annotations

import subprocess
import sys

PHYSICS = ("sitl_plant.model", "sitl_plant.disturbances", "sitl_plant.uncertainty", "offboard.simulate",
           "offboard.sensors")


def loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys\nprint(' '.join(sys.modules))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_the_flight_path_imports_no_plant_physics():
    loaded = loaded_after("import offboard.app, offboard.flight_cli, offboard.recording, offboard.cli as c\n"
                          "c.build_parser(with_simulate=False).parse_args(['fly', '--udp', '14540'])")
    assert "offboard.app" in loaded and "offboard.metrics" in loaded
    assert not loaded & set(PHYSICS), sorted(loaded & set(PHYSICS))


def test_simulate_still_loads_them():
    assert "sitl_plant.model" in loaded_after("import offboard.cli as c\nc.build_parser()")
