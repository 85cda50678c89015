"""The thrust a reference asks of a vehicle (offboard/analysis/thrust_budget.py) and the script that tabulates it."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.analysis.thrust_budget import thrust_budget
from offboard.trajectories.spec import from_spec
from sitl_plant import disturbances
from sitl_plant.vehicle.params import load_vehicle

OS4 = load_vehicle("os4")
REPO = Path(__file__).resolve().parents[1]


def test_hover_asks_for_the_weight_and_an_upward_push_takes_it_off():
    t = np.linspace(0.0, 4.0, 401)
    calm = thrust_budget(OS4, from_spec("hover"), t)
    np.testing.assert_allclose(calm.need_n, OS4.weight_n, rtol=1e-12)
    assert calm.hover_share == pytest.approx(OS4.weight_n / OS4.max_thrust_n)
    lift = disturbances.step((0.0, 0.0, 0.5 * OS4.weight_n), 2.0)      # half the weight, upwards, from 2 s
    pushed = thrust_budget(OS4, from_spec("hover"), t, lift)
    np.testing.assert_allclose(pushed.need_n[t < 2.0], OS4.weight_n, rtol=1e-12)
    np.testing.assert_allclose(pushed.need_n[t > 2.0], 0.5 * OS4.weight_n, rtol=1e-12)
    assert pushed.time_above(0.9 * calm.hover_share) == pytest.approx(2.0, abs=0.02)


def test_the_helix_asks_for_its_centripetal_acceleration_and_drag_on_top_of_the_weight():
    helix = from_spec("helix:z=2")
    t = np.linspace(5.0, 10.0, 51)
    budget = thrust_budget(OS4, helix, t)
    for k, tk in enumerate(t):
        ref = helix.sample(float(tk))
        force = OS4.mass_kg * (np.asarray(ref.a_enu) + [0.0, 0.0, OS4.gravity_m_s2])
        force += np.asarray(OS4.drag_n_per_m_s) * np.asarray(ref.v_enu)
        assert budget.need_n[k] == pytest.approx(math.hypot(*force), rel=1e-12)
    assert (budget.need_n > OS4.weight_n).all()


def test_the_script_tabulates_the_thrust_limited_draws():
    proc = subprocess.run([sys.executable, "scripts/thrust_budget.py", "--seeds", "300004,300013"], cwd=REPO,
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| 3000")]
    assert len(rows) == 2
    share = {int(r.split("|")[1]): float(r.split("|")[4].split()[2]) for r in rows}   # "up to 98.7 %"
    assert share[300004] > 95.0 and share[300013] < 75.0
    bad = subprocess.run([sys.executable, "scripts/thrust_budget.py", "--seeds", "x"], cwd=REPO,
                         check=False, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--seeds" in bad.stderr.splitlines()[-1]
    for option in ("--disturbance", "--trajectory"):
        bad = subprocess.run([sys.executable, "scripts/thrust_budget.py", option, "bogus"], cwd=REPO,
                             check=False, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "bogus" in bad.stderr.splitlines()[-1] and "Traceback" not in bad.stderr
    calm = subprocess.run([sys.executable, "scripts/thrust_budget.py", "--seeds", "300004", "--disturbance", "none"],
                          cwd=REPO, check=False, capture_output=True, text=True, timeout=60)
    assert calm.returncode == 0, calm.stderr
    row = next(line for line in calm.stdout.splitlines() if line.startswith("| 300004"))
    assert row.split("|")[3].strip() == row.split("|")[4].strip().removeprefix("up to ")   # no disturbance: equal
