"""The fused numba loop (offboard.sim.fused_loop) against simulate()'s Python loop: the same numbers to the bit.

Each case flies the same controller, trajectory and plant twice, `fused=True` and `fused=False`, and compares every
array of the two SimResults (time series, signals, metrics, divergence) and the controller's state afterwards
with `np.array_equal` (NaN-aware), so one flipped bit anywhere fails.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from offboard.controllers.registry import make_controller
from offboard.sim.fused_loop import chunk_steps
from offboard.sim.protocol import PROTOCOLS
from offboard.sim.sensors import SensorConfig
from offboard.sim.simulate import simulate
from offboard.trajectories.analytic import Helix
from offboard.trajectories.spec import from_spec
from sitl_plant.disturbances import gusts, paper_sinusoid
from sitl_plant.uncertainty import sample_uncertainty
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")


def _fields(result) -> dict[str, np.ndarray]:
    out = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)
           if isinstance(getattr(result, f.name), np.ndarray)}
    out.update({f"signal {k}": v for k, v in result.signals.items()})
    out.update({f"metric {w} {k}": v for w, rows in result.metrics.items() for k, v in rows.items()})
    return out


def _assert_same(name: str, trajectory=None, true_params=NOMINAL, **kwargs):
    """Fly both loops; every array equal to the bit; returns the fused run's result."""
    runs = []
    for fused in (True, False):
        ctrl = make_controller(name, NOMINAL)
        result = simulate(ctrl, trajectory or Helix(), true_params=true_params, fused=fused, **kwargs)
        runs.append((result, ctrl))
    (fast, c_fast), (slow, c_slow) = runs
    a, b = _fields(fast), _fields(slow)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key
    for live in ("state", "out"):     # the controller's own arrays afterwards
        assert np.array_equal(getattr(c_fast.loop_kernel(), live), getattr(c_slow.loop_kernel(), live), equal_nan=True)
    return fast


@pytest.mark.parametrize("name", ["amrise", "mrise", "se3", "se3i"])
def test_helix_on_trajectory_is_bitwise_the_python_loop(name):
    r = _assert_same(name, duration_s=3.0)
    assert r.signals and r.t.shape[0] == 1501 and not r.diverged.any()


def test_the_px4_cascade_runs_in_the_python_loop():
    from offboard.sim.fused_loop import supports
    assert not supports(make_controller("px4", NOMINAL))
    assert all(supports(make_controller(name, NOMINAL)) for name in ("amrise", "mrise", "se3", "se3i"))


@pytest.mark.parametrize("name", ["mrise", "se3i", "se3"])
def test_realistic_protocol_noise_bias_walk_delay_and_ground_start_are_bitwise_the_python_loop(name):
    """PX4 SITL IMU noise, bias walk and one sample of delay (the comparison's protocol), from the ground, with a
    batch larger than one chunk's noise block so the draws cross chunk boundaries."""
    sensors = dataclasses.replace(PROTOCOLS["realistic"].sensors, accel_bias_std_m_s2=0.05, gyro_bias_std_rad_s=0.002,
                                  delay_steps=2)
    params = sample_uncertainty(NOMINAL, 0.1, 40, seed=3)[0]
    assert chunk_steps(len(params), 4) < 2500   # the 5 s flight spans several chunks
    r = _assert_same(name, from_spec("figure8:z=1.5"), params, duration_s=5.0, sensors=sensors, start="ground", seed=11,
                     record_every=3, signals_every=7)
    assert r.x.shape[1] == 40 and (name != "mrise" or r.signals["saturated"].dtype == np.bool_)


def test_exact_omega_dot_disturbance_and_motor_fault_are_bitwise_the_python_loop():
    r = _assert_same("amrise", duration_s=2.0, sensors=SensorConfig(omega_dot="exact"),
                     disturbance=paper_sinusoid(0.5, t0_s=0.3) + gusts((0.2, 0.2, 0.1), 0.5, seed=4),
                     motor_effectiveness=[1.0, 0.8, 1.0, 1.0], motor_fault_t0_s=0.5, trajectory=from_spec("hover:z=1"))
    assert r.metrics["run"]["saturated_s"].shape == (1,)


def test_divergence_stops_both_loops_at_the_same_step():
    """A motor that dies at 0.2 s: every vehicle diverges and both loops stop at the same control step."""
    r = _assert_same("amrise", duration_s=6.0, n=2, motor_effectiveness=[1.0, 0.0, 1.0, 1.0], motor_fault_t0_s=0.2)
    assert r.diverged.all() and r.t[-1] < 5.0


def _metrics_equal(a, b) -> None:
    for w in a.metrics:
        for k in a.metrics[w]:
            assert np.array_equal(a.metrics[w][k], b.metrics[w][k], equal_nan=True), (w, k)
    for name in ("diverged", "t_diverged", "max_height_m", "never_lifted", "t_ground_contact", "grounded"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


def test_a_batch_on_two_threads_has_the_python_loops_metrics_to_the_bit():
    """Noise, bias walk and delay, an odd batch split in two and in three, some vehicles diverging on a dead motor:
    every metric and divergence time as the one-thread Python loop's."""
    params = sample_uncertainty(NOMINAL, 0.2, 9, seed=5)[0]
    sensors = dataclasses.replace(PROTOCOLS["realistic"].sensors, delay_steps=1)
    dead = np.ones((9, 4))
    dead[0:4, 1] = 0.0     # vehicles 0-3 lose a motor: the first part of either split stops early, the rest fly on
    runs = [simulate(make_controller("amrise", NOMINAL), Helix(), true_params=params, duration_s=4.0,
                     sensors=sensors, seed=2, record_every=0, signals_every=0, motor_effectiveness=dead,
                     motor_fault_t0_s=0.3, fused=fused, threads=threads)
            for fused, threads in ((False, 1), (True, 2), (True, 3))]
    assert runs[0].diverged[0:4].all() and not runs[0].diverged[4:].any()
    for threaded in runs[1:]:
        _metrics_equal(threaded, runs[0])


def test_ground_contact_and_a_vehicle_that_never_lifts_off_are_the_python_loops_to_the_bit():
    """From the ground, one vehicle too weak to lift its weight (true K_T -60 %), one whose motors drop to 30 % at
    3 s (it comes down and strikes the ground), two that fly: the fused loop with its time series, and a batch on
    two threads (two lanes, each with a grounded vehicle), give the Python loop's outcome to the bit."""
    weak = NOMINAL.scaled(thrust_coeff=-0.6)
    params = [weak, NOMINAL, NOMINAL, NOMINAL]
    faults = np.ones((4, 4))
    faults[1] = 0.3
    kw = {"trajectory": from_spec("hover:z=2"), "true_params": params, "duration_s": 4.5, "start": "ground",
          "motor_effectiveness": faults, "motor_fault_t0_s": 3.0}
    r = _assert_same("amrise", **kw)
    assert np.array_equal(r.never_lifted, [True, False, False, False])
    assert np.array_equal(r.grounded, [True, True, False, False]) and not r.diverged.any()
    assert 3.0 < r.t_ground_contact[1] < 4.5 and np.isnan(r.t_ground_contact[[0, 2, 3]]).all()
    batch = [simulate(make_controller("amrise", NOMINAL), fused=fused, threads=threads, record_every=0, signals_every=0,
                      **{**kw, "true_params": [weak, NOMINAL] * 2, "motor_effectiveness": faults[[0, 1, 0, 1]]})
             for fused, threads in ((False, 1), (True, 2))]
    assert np.array_equal(batch[0].grounded, [True, True, True, True])       # the first pair again in each lane
    _metrics_equal(batch[1], batch[0])


def test_threads_are_refused_with_one_line_and_ignored_for_time_series():
    with pytest.raises(ValueError, match="threads: must be an integer >= 1, got 0"):
        simulate(make_controller("amrise", NOMINAL), Helix(), true_params=NOMINAL, duration_s=0.1, threads=0)
    one, two = (simulate(make_controller("amrise", NOMINAL), Helix(), true_params=[NOMINAL] * 4, duration_s=0.5,
                         threads=threads) for threads in (1, 2))
    assert np.array_equal(one.x, two.x) and one.signals.keys() == two.signals.keys()
