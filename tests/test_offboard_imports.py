"""A MAVLink flight (`offboard --udp`, `offboard.flight.app.fly`) loads none of the plant's physics: the tracking metrics
live in offboard.controllers.metrics, the in-process closed loop is imported by `offboard simulate` only. Checked in a fresh
interpreter, as the command starts."""
from __future__ import annotations

import subprocess
import sys

PHYSICS = ("sitl_plant.model", "sitl_plant.disturbances", "sitl_plant.uncertainty", "offboard.sim.simulate",
           "offboard.sim.sensors")


def loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys\nprint(' '.join(sys.modules))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_the_flight_path_imports_no_plant_physics():
    loaded = loaded_after("import offboard.flight.app, offboard.cli.fly, offboard.logs.recorder, offboard.cli.main as c\n"
                          "c.build_parser(with_simulate=False).parse_args(['fly', '--udp', '14540'])")
    assert "offboard.flight.app" in loaded and "offboard.controllers.metrics" in loaded
    assert not loaded & set(PHYSICS), sorted(loaded & set(PHYSICS))


def test_simulate_still_loads_them():
    assert "sitl_plant.model" in loaded_after("import offboard.cli.main as c\nc.build_parser()")
