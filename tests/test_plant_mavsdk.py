"""MAVSDK 4.1 (PyPI `mavsdk`, the native C++ library) as its own process against a real `sitl-plant` process on
the ground-station link (issue 27): a mission of three waypoints uploaded, downloaded, flown to its end; a go-to;
return to launch, landing and disarm within 2 m of home; an out-of-range PARAM_SET refused at once. The client is
tests/mavsdk_client.py, one JSON line per step; the plant's own statistics file says where the vehicle ended.

Real time (a ground station cannot drive the lockstep clock): about 40 s of wall time. Nothing here is a timed
assertion: every wait is an upper bound on a state that must come."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.plant_harness import PlantProcess

pytest.importorskip("mavsdk", reason="MAVSDK is not installed (pip install -e '.[test]')")
CLIENT = Path(__file__).with_name("mavsdk_client.py")


def test_mavsdk_mission_goto_return_land_disarm(tmp_path):
    with PlantProcess(tmp_path, gcs=True) as plant:
        proc = subprocess.run([sys.executable, str(CLIENT), str(plant.gcs_remote_port)], capture_output=True,
                              text=True, timeout=400)
    steps = {s["step"]: s for s in (json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{"))}
    assert "error" not in steps and proc.returncode == 0, (steps.get("error"), proc.stderr[-3000:])
    assert steps["param"]["out_of_range"].endswith("VALUE_OUT_OF_RANGE")      # PARAM_ERROR: no retries, no timeout
    assert steps["param"]["cruise"] == 5.0 and steps["param"]["rtl_alt"] == 7.0
    down, up = steps["download"]["items"], steps["download"]["uploaded"]
    assert len(down) == len(up) == 3
    for d, u in zip(down, up):
        assert d == pytest.approx(u, abs=1e-6)
    m = steps["mission"]
    assert (m["current"], m["total"]) == (3, 3) and m["armed"] and m["in_air"]
    assert m["error_m"] < 1.5                                  # at the last waypoint (1 m acceptance radius)
    assert steps["goto"]["error_after_3s_m"] < 0.3             # went there and holds
    r = steps["return"]
    assert r["home_distance_m"] < 2.0 and r["height_m"] < 0.05 and not r["armed"] and not r["in_air"]
    assert r["highest_m"] == pytest.approx(7.0, abs=0.8)       # climbed to RTL_RETURN_ALT on the way
    rc, stats, _ = plant.result
    final = stats["final_state"]
    assert rc == 0 and not final["armed"] and final["p_enu_m"][2] == 0.0
    assert math.hypot(*final["p_enu_m"][:2]) < 2.0             # the plant's own truth agrees
