"""The full loop over attitude effectiveness and motor lag (offboard/analysis/loop_stability.worst_real_grid) and the
script that tabulates it (scripts/effectiveness_stability.py)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from offboard.analysis.loop_stability import worst_real, worst_real_grid, with_attitude_effectiveness
from offboard.controllers.gains import load_gains
from offboard.sim.protocol import get_protocol
from sitl_plant.vehicle.params import load_vehicle

OS4 = load_vehicle("os4")
SENSORS = get_protocol("realistic").sensors
SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "effectiveness_stability.py"


def test_a_ratio_divides_the_inertia_and_keeps_the_rest():
    v = with_attitude_effectiveness(OS4, 2.0)
    assert v.inertia_kg_m2 == pytest.approx(tuple(i / 2.0 for i in OS4.inertia_kg_m2))
    assert v.mass_kg == OS4.mass_kg and v.hover_motor_speed_rad_s == OS4.hover_motor_speed_rad_s
    with pytest.raises(ValueError, match="must be > 0"):
        with_attitude_effectiveness(OS4, 0.0)


def test_the_grid_at_ratio_one_is_the_gate_and_a_stiffer_vehicle_at_short_lag_is_not_stable():
    """Row ratio = 1 is what the gate computes; the shipped MRISE file, unstable at the shortest +-30 % lag on the
    nominal vehicle already, is more so with 1.5 times the attitude effectiveness (the fast attitude mode grows)."""
    gains = load_gains("mrise")
    lags = np.array([10.8e-3, 20e-3])
    grid = worst_real_grid(gains, OS4, lags, (1.0, 1.5), SENSORS)
    assert grid.shape == (2, 2)
    np.testing.assert_array_equal(grid[0], worst_real(gains, OS4, lags, SENSORS))
    assert grid[1, 0] > grid[0, 0] > 0.0


def _script():
    spec = importlib.util.spec_from_file_location("effectiveness_stability", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_script_prints_a_table_per_regime_and_refuses_a_missing_file(capsys):
    mod = _script()
    assert mod.main(["--gains", "mrise", "--ratios", "1,1.5"]) == 0
    out = capsys.readouterr().out
    assert out.count("| ratio \\ lag [ms] |") == 2 and "| 1.5 |" in out
    assert mod.main(["--gains", "nope.toml"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("effectiveness_stability: nope.toml: cannot read") and "\n" not in err
