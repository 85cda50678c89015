"""Vehicle parameter files, parametric uncertainty, and the `sitl-plant` command's error handling."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl_plant.vehicle.params import UNCERTAIN_FIELDS, ParamsError, load_vehicle
from sitl_plant.uncertainty import UNCERTAIN_NAMES, apply_uncertainty, sample_uncertainty

REPO = Path(__file__).resolve().parents[1]
OS4_TEXT = (REPO / "sitl_plant" / "vehicle" / "os4.toml").read_text()
OS4 = load_vehicle("os4")


@pytest.mark.parametrize("name, hover", [("os4", 225.7), ("luukkonen", 620.6)])
def test_shipped_vehicles_load_with_the_documented_hover_speed(name, hover):
    params = load_vehicle(name)
    assert params.name == name
    assert params.hover_motor_speed_rad_s == pytest.approx(hover, abs=0.05)
    assert params.max_thrust_n > params.weight_n


def _edit(text: str, key: str, value: str | None) -> str:
    lines = [ln for ln in text.splitlines() if not ln.startswith(f"{key} =")]
    if value is not None:
        lines.append(f"{key} = {value}")
    return "\n".join(lines) + "\n"


BAD_FILES = [
    ("missing", _edit(OS4_TEXT, "mass_kg", None), "mass_kg", "missing"),
    ("unknown", OS4_TEXT + "colour = 3\n", "colour", "unknown field"),
    ("negative", _edit(OS4_TEXT, "arm_length_m", "-0.2"), "arm_length_m", "must be > 0"),
    ("non_numeric", _edit(OS4_TEXT, "thrust_coeff_n_s2_per_rad2", '"fast"'), "thrust_coeff_n_s2_per_rad2",
     "expected a number"),
    ("vector", _edit(OS4_TEXT, "inertia_kg_m2", "[1e-3, 1e-3]"), "inertia_kg_m2", "list of 3 numbers"),
    ("bad_toml", OS4_TEXT + "mass_kg 0.6\n", None, "not valid TOML"),
]


@pytest.mark.parametrize("label, text, field, problem", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_parameter_files_give_one_line_naming_file_and_field(tmp_path, label, text, field, problem):
    path = tmp_path / f"{label}.toml"
    path.write_text(text)
    with pytest.raises(ParamsError) as info:
        load_vehicle(path)
    message = str(info.value)
    prefix = f"{path}: {field}: " if field else f"{path}: "
    assert message.startswith(prefix) and problem in message and "\n" not in message


def test_missing_file_and_unknown_name(tmp_path):
    with pytest.raises(ParamsError, match=r"^.*nope\.toml: cannot read: "):
        load_vehicle(tmp_path / "nope.toml")
    with pytest.raises(ParamsError, match=r"^nope: no such vehicle \(shipped: .*os4"):
        load_vehicle("nope")


# --- uncertainty ---------------------------------------------------------------------------------------------
def test_apply_uncertainty_scales_each_named_parameter():
    true = apply_uncertainty(OS4, {"mass": 0.1, "inertia": -0.05, "drag": 0.2})
    assert true.mass_kg == pytest.approx(0.715)
    np.testing.assert_allclose(true.inertia_kg_m2, np.array(OS4.inertia_kg_m2) * 0.95)
    np.testing.assert_allclose(true.drag_n_per_m_s, np.array(OS4.drag_n_per_m_s) * 1.2)
    np.testing.assert_allclose(true.rot_friction_nm_per_rad2_s2, np.array(OS4.rot_friction_nm_per_rad2_s2) * 1.2)
    assert true.thrust_coeff_n_s2_per_rad2 == OS4.thrust_coeff_n_s2_per_rad2
    assert apply_uncertainty(OS4, {}) == OS4


@pytest.mark.parametrize("deltas, match", [({"wingspan": 0.1}, "wingspan: unknown"), ({"mass": -1.0}, "mass: must"),
                                           ({"mass": "big"}, "mass: expected a number")])
def test_apply_uncertainty_rejects_bad_deltas(deltas, match):
    with pytest.raises(ParamsError, match=match):
        apply_uncertainty(OS4, deltas)


@pytest.mark.parametrize("distribution", ["uniform", "truncnormal"])
def test_sampling_is_reproducible_and_bounded(distribution):
    a, da = sample_uncertainty(OS4, 0.15, 200, seed=11, distribution=distribution)
    b, db = sample_uncertainty(OS4, 0.15, 200, seed=11, distribution=distribution)
    _, dc = sample_uncertainty(OS4, 0.15, 200, seed=12, distribution=distribution)
    np.testing.assert_array_equal(da, db)
    assert a == b and not np.array_equal(da, dc)
    assert da.shape == (200, len(UNCERTAIN_FIELDS)) and np.abs(da).max() <= 0.15
    assert np.abs(da).max() > 0.12                          # the bounds are actually used
    masses = np.array([p.mass_kg for p in a])
    np.testing.assert_allclose(masses, OS4.mass_kg * (1 + da[:, UNCERTAIN_NAMES.index("mass")]))
    if distribution == "truncnormal":                        # sigma = level / 2
        assert da.std() == pytest.approx(0.075 * 0.88, rel=0.1)   # std of N(0,1) truncated at 2 sigma: 0.88


def test_per_parameter_levels_leave_other_columns_untouched():
    _, only_mass = sample_uncertainty(OS4, {"mass": 0.1}, 50, seed=4)
    _, both = sample_uncertainty(OS4, {"mass": 0.1, "thrust_coeff": 0.2}, 50, seed=4)
    m, kt = UNCERTAIN_NAMES.index("mass"), UNCERTAIN_NAMES.index("thrust_coeff")
    np.testing.assert_array_equal(np.delete(only_mass, m, axis=1), 0.0)
    np.testing.assert_array_equal(only_mass[:, m], both[:, m])
    assert np.abs(both[:, kt]).max() > 0.15


@pytest.mark.parametrize("kwargs, match", [
    ({"level": 1.5}, "level: expected a fraction"), ({"level": {"mass": -0.1}}, "mass: expected a fraction"),
    ({"level": {"colour": 0.1}}, "colour: unknown"), ({"level": 0.1, "distribution": "cauchy"}, "distribution"),
    ({"level": 0.1, "n": 0}, "n: expected a positive integer"),
])
def test_sampling_rejects_bad_arguments(kwargs, match):
    args = {"n": 3, "seed": 1} | kwargs
    with pytest.raises(ParamsError, match=match):
        sample_uncertainty(OS4, **args)


# --- the command ---------------------------------------------------------------------------------------------
def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_plant", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("label, text, field, problem", BAD_FILES[:4] + BAD_FILES[5:],
                         ids=[b[0] for b in BAD_FILES[:4] + BAD_FILES[5:]])
def test_cli_bad_vehicle_file_exits_2_with_one_line(tmp_path, label, text, field, problem):
    path = tmp_path / f"{label}.toml"
    path.write_text(text)
    result = run_cli("--hover", "1", "--vehicle", str(path))
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    prefix = f"sitl-plant: error: {path}: {field}: " if field else f"sitl-plant: error: {path}: "
    assert len(lines) == 1 and lines[0].startswith(prefix) and problem in lines[0]
    assert "Traceback" not in result.stderr and result.stdout == ""


@pytest.mark.parametrize("args, problem", [(["--vehicle", "/no/such/file.toml", "--hover", "1"], "cannot read"),
                                           (["--hover", "-1"], "--hover: must be"),
                                           (["--hover", "1", "--dt", "abc"], "--dt: expected a number")])
def test_cli_bad_arguments_exit_2_with_one_line(args, problem):
    result = run_cli(*args)
    lines = result.stderr.splitlines()
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("sitl-plant: error: ")
    assert problem in lines[0] and "Traceback" not in result.stderr


def test_cli_hover_prints_every_second_and_the_drift():
    result = run_cli("--hover", "3", "--vehicle", "luukkonen", "--dt", "0.002")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 5 and lines[-2].startswith("t=   3.000 s")
    assert lines[-1].startswith("drift: ") and float(lines[-1].split()[1]) < 1e-3


def test_cli_help_offers_the_in_process_hover():
    result = run_cli("--help")
    assert result.returncode == 0 and "--hover SECONDS" in result.stdout
