"""d1(t) [N] / d2(t) [N m] profiles, their config tables, and how the plant applies them (frames, timing)."""
from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from sitl_plant import disturbances as dist
from sitl_plant.disturbances import DisturbanceError, disturbance_from_dict
from sitl_plant.model import IDX_V, IDX_W, Plant, resting_state
from sitl_plant.vehicle.params import ParamsError, load_vehicle
from sitl_plant.vehicle.rotations import quat_from_euler

OS4 = load_vehicle("os4")


def d1(d, t):
    return d.evaluate(t)[0]


def d2(d, t):
    return d.evaluate(t)[1]


def test_off_is_zero():
    for t in (-1.0, 0.0, 100.0):
        np.testing.assert_array_equal(np.concatenate(dist.off().evaluate(t)), 0.0)


def test_step_switches_on_at_t0_on_its_target_only():
    d = dist.step((1.0, -2.0, 3.0), 2.0, target="d2")
    np.testing.assert_array_equal(d2(d, 1.999), 0.0)
    np.testing.assert_array_equal(d2(d, 2.0), [1.0, -2.0, 3.0])
    np.testing.assert_array_equal(d1(d, 5.0), 0.0)


def test_smooth_step_is_c1_and_reaches_the_value_after_the_rise_time():
    d = dist.smooth_step((0.0, 0.0, 2.0), 1.0, 0.5)
    assert d1(d, 1.0)[2] == 0.0
    assert d1(d, 1.25)[2] == pytest.approx(1.0)          # smootherstep(1/2) = 1/2
    assert d1(d, 1.5)[2] == 2.0 and d1(d, 9.0)[2] == 2.0
    h = 1e-6
    for t in (1.0, 1.5):                                    # zero slope at both ends
        assert abs(d1(d, t + h)[2] - d1(d, t - h)[2]) / (2 * h) < 1e-4
    assert (d1(d, 1.25 + h)[2] - d1(d, 1.25 - h)[2]) / (2 * h) == pytest.approx(2.0 * 1.875 / 0.5, rel=1e-6)


def test_paper_sinusoid_is_a_sin_cos_sin_from_15s():
    d = dist.paper_sinusoid()
    np.testing.assert_array_equal(d1(d, 14.99), 0.0)
    for t in (15.0, 17.3, 40.0):
        np.testing.assert_allclose(d1(d, t), 0.5 * np.array([math.sin(t), math.cos(t), math.sin(t)]), atol=1e-15)
    np.testing.assert_array_equal(d2(d, 20.0), 0.0)
    np.testing.assert_allclose(d1(dist.paper_sinusoid(5.0, 0.0), 1.0), 5.0 * np.array([math.sin(1), math.cos(1),
                                                                                         math.sin(1)]))


def test_sinusoid_amplitude_omega_phase():
    d = dist.sinusoid((1.0, 2.0, 3.0), 4.0, (0.1, 0.2, 0.3), 0.5, target="d2")
    t = 0.7
    np.testing.assert_allclose(d2(d, t), np.array([1, 2, 3]) * np.sin(4.0 * t + np.array([0.1, 0.2, 0.3])))


def test_gusts_are_reproducible_for_a_seed_and_start_at_zero():
    a = dist.gusts((0.5, 0.5, 0.2), 0.4, seed=7, t0_s=3.0, duration_s=60.0)
    b = dist.gusts((0.5, 0.5, 0.2), 0.4, seed=7, t0_s=3.0, duration_s=60.0)
    c = dist.gusts((0.5, 0.5, 0.2), 0.4, seed=8, t0_s=3.0, duration_s=60.0)
    times = np.linspace(0.0, 70.0, 777)
    va, vb, vc = (np.array([d1(d, t) for t in times]) for d in (a, b, c))
    np.testing.assert_array_equal(va, vb)
    assert np.abs(va - vc).max() > 0.1
    np.testing.assert_array_equal(d1(a, 2.999), 0.0)
    np.testing.assert_array_equal(d1(a, 3.0), 0.0)


def test_gusts_statistics_interpolation_and_hold():
    d = dist.gusts((0.5, 1.0, 0.2), 0.3, seed=1, duration_s=600.0, grid_dt_s=0.01)
    samples = d.terms[0].samples
    np.testing.assert_allclose(samples[1000:].std(axis=0), [0.5, 1.0, 0.2], rtol=0.1)   # stationary std
    lag = round(0.3 / 0.01)
    x = samples[1000:, 1]
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.05)  # correlation time
    np.testing.assert_allclose(d1(d, 0.125), 0.5 * (samples[12] + samples[13]), atol=1e-15)  # linear interpolation
    np.testing.assert_array_equal(d1(d, 1e4), samples[-1])                                    # held after the end


def test_terms_add():
    d = dist.step((1.0, 0.0, 0.0), 0.0) + dist.step((0.0, 2.0, 0.0), 1.0) + dist.step((0.0, 0.0, 3.0), 0.0, target="d2")
    np.testing.assert_array_equal(d1(d, 2.0), [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(d2(d, 2.0), [0.0, 0.0, 3.0])


@pytest.mark.parametrize("call", [
    lambda: dist.step((1.0, 2.0), 0.0),
    lambda: dist.step((1.0, 2.0, "x"), 0.0),
    lambda: dist.step((1.0, 2.0, 3.0), 0.0, target="d3"),
    lambda: dist.smooth_step((1.0, 2.0, 3.0), 0.0, 0.0),
    lambda: dist.gusts((1.0, -1.0, 1.0), 0.5, seed=1),
    lambda: dist.gusts((1.0, 1.0, 1.0), 0.0, seed=1),
    lambda: dist.gusts((1.0, 1.0, 1.0), 0.5, seed=-1),
    lambda: dist.sinusoid((1.0, 1.0, 1.0), float("nan")),
])
def test_bad_constructor_arguments_raise(call):
    with pytest.raises(DisturbanceError):
        call()


# --- in the plant: frames and timing -------------------------------------------------------------------------
def no_drag(p):
    return dataclasses.replace(p, drag_n_per_m_s=(0.0, 0.0, 0.0), rot_friction_nm_per_rad2_s2=(0.0, 0.0, 0.0))


def test_d1_is_a_world_force_and_can_hold_the_weight():
    params = no_drag(OS4)
    x0 = resting_state(1, (0.0, 0.0, 1.0))
    x0[0, 6:10] = quat_from_euler(0.4, 0.2, 1.0)                        # attitude must not matter for d1
    d = dist.step((0.0, 0.0, params.weight_n), 0.0) + dist.step((0.65, 0.0, 0.0), 0.0)
    plant = Plant(params, x0=x0, disturbance=d)
    np.testing.assert_allclose(plant.derivatives()[0, IDX_V], [0.65 / params.mass_kg, 0.0, 0.0], atol=1e-12)
    plant.step(np.zeros(4), 1000)
    assert plant.x[0, 2] == pytest.approx(1.0, abs=1e-12)
    assert plant.x[0, 0] == pytest.approx(0.5 * 0.65 / params.mass_kg, rel=1e-9)


def test_d2_is_a_body_torque():
    params = no_drag(OS4)
    x0 = resting_state(1, (0.0, 0.0, 5.0))
    x0[0, 6:10] = quat_from_euler(0.0, 0.0, math.pi / 2)                # yawed 90 deg: body x is world y
    plant = Plant(params, x0=x0, disturbance=dist.step((0.01, 0.0, 0.0), 0.0, target="d2"))
    np.testing.assert_allclose(plant.derivatives()[0, IDX_W], [0.01 / params.inertia_kg_m2[0], 0.0, 0.0],
                               atol=1e-15)
    np.testing.assert_allclose(plant.wrench()["d2_flu_nm"][0], [0.01, 0.0, 0.0])


def test_plant_evaluates_disturbances_at_its_own_time():
    plant = Plant(OS4, x0=resting_state(1, (0.0, 0.0, 100.0)), disturbance=dist.paper_sinusoid(0.5, 0.01))
    np.testing.assert_array_equal(plant.wrench()["d1_enu_n"][0], 0.0)
    plant.step(np.zeros(4), 20)
    t = plant.t
    np.testing.assert_allclose(plant.wrench()["d1_enu_n"][0], 0.5 * np.array([math.sin(t), math.cos(t), math.sin(t)]))


# --- config tables -------------------------------------------------------------------------------------------
TABLE = """
[disturbance]
d1 = [
  { kind = "paper_sinusoid", amplitude_n = 0.5, t0_s = 15.0 },
  { kind = "smooth_step", value_n = [0.1, 0.0, 0.0], t0_s = 2.0, rise_time_s = 1.0 },
  { kind = "gusts", sigma_n = [0.2, 0.2, 0.1], tau_s = 0.5, seed = 42, duration_s = 30.0 },
]
[[disturbance.d2]]
kind = "step"
value_nm = [0.0, 0.0, 0.005]
t0_s = 5.0
[[disturbance.d2]]
kind = "sinusoid"
amplitude_nm = [0.001, 0.001, 0.0]
omega_rad_s = 2.0
"""


def test_config_table_builds_the_same_disturbance_as_the_constructors():
    table = tomllib.loads(TABLE)["disturbance"]
    built = disturbance_from_dict(table, "scenario.toml", "disturbance.")
    expected = (dist.paper_sinusoid(0.5, 15.0) + dist.smooth_step((0.1, 0.0, 0.0), 2.0, 1.0)
                + dist.gusts((0.2, 0.2, 0.1), 0.5, seed=42, duration_s=30.0)
                + dist.step((0.0, 0.0, 0.005), 5.0, target="d2") + dist.sinusoid((0.001, 0.001, 0.0), 2.0, target="d2"))
    for t in np.linspace(0.0, 40.0, 91):
        for a, b in zip(built.evaluate(t), expected.evaluate(t)):
            np.testing.assert_array_equal(a, b)
    assert disturbance_from_dict({}, "x").terms == ()
    assert disturbance_from_dict({"d1": {"kind": "off"}}, "x").terms == ()


@pytest.mark.parametrize("data, key, problem", [
    ({"d3": []}, "disturbance.d3", "unknown key"),
    ({"d1": 5}, "disturbance.d1", "expected a table"),
    ({"d1": [{"kind": "wind"}]}, "disturbance.d1[0].kind", "expected one of"),
    ({"d1": [{"kind": "step", "value_nm": [0, 0, 1]}]}, "disturbance.d1[0].value_nm", "unknown key"),
    ({"d2": [{"kind": "step", "value_n": [0, 0, 1]}]}, "disturbance.d2[0].value_n", "unknown key"),
    ({"d1": [{"kind": "step"}]}, "disturbance.d1[0].value_n", "missing"),
    ({"d1": [{"kind": "step", "value_n": [0, 1]}]}, "disturbance.d1[0].value_n", "list of 3 numbers"),
    ({"d1": [{"kind": "step", "value_n": [0, 1, "a"]}]}, "disturbance.d1[0].value_n[2]", "expected a number"),
    ({"d1": [{"kind": "step", "value_n": [0, 0, 1], "t0_s": "now"}]}, "disturbance.d1[0].t0_s", "a number"),
    ({"d1": [{"kind": "smooth_step", "value_n": [0, 0, 1], "rise_time_s": 0}]}, "disturbance.d1[0].rise_time_s",
     "> 0"),
    ({"d2": [{"kind": "gusts", "sigma_nm": [0, -1, 0], "tau_s": 1, "seed": 1}]}, "disturbance.d2[0].sigma_nm[1]",
     ">= 0"),
    ({"d2": [{"kind": "gusts", "sigma_nm": [0, 1, 0], "tau_s": 1, "seed": 1.5}]}, "disturbance.d2[0].seed",
     "integer"),
    ({"d2": [{"kind": "paper_sinusoid"}]}, "disturbance.d2[0].kind", "only allowed in d1"),
])
def test_bad_config_entries_give_one_line_naming_source_and_key(data, key, problem):
    with pytest.raises(DisturbanceError) as info:
        disturbance_from_dict(data, "scenario.toml", "disturbance.")
    message = str(info.value)
    assert message.startswith(f"scenario.toml: {key}: ") and problem in message and "\n" not in message
    assert isinstance(info.value, ParamsError) and isinstance(info.value, ValueError)
