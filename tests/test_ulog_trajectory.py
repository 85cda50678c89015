"""`ulog:FILE`: a PX4 log's vehicle_local_position as a reference path, fitted with derivatives up to snap, NED ->
ENU, yaw from vehicle_attitude, shifted to the hover point; too aggressive paths refused; flown in the plant."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from offboard.controllers.amrise import AdaptiveMrise
from offboard.controllers.gains import load_gains
from offboard.logs.ulog import topics as tp
from offboard.logs.ulog.writer import ULogWriter
from offboard.sim.simulate import simulate
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle

SITL = Path(__file__).resolve().parents[1] / "tests" / "data" / "px4-ulog" / "sample_px4_events.ulg"
W = 0.5   # [rad/s] of the synthetic path


def _synthetic(path: Path, amplitude_m: float = 1.0, w: float = W, rate_hz: float = 50.0, yaw_rate: float = 0.2,
               duration_s: float = 20.0) -> Path:
    """A log whose vehicle flies x_N = A sin(w t), y_E = 0.3 t, 1 m up + 0.5 (1 - cos(w t)), yaw_NED = yaw_rate t."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    lp = np.zeros(len(t), tp.VEHICLE_LOCAL_POSITION.dtype)
    lp["timestamp"] = np.round(t * 1e6).astype(np.uint64) + 10_000
    lp["x"], lp["y"], lp["z"] = amplitude_m * np.sin(w * t), 0.3 * t, -(1.0 + 0.5 * (1 - np.cos(w * t)))
    att = np.zeros(len(t), tp.VEHICLE_ATTITUDE.dtype)
    att["timestamp"] = lp["timestamp"]
    yaw = yaw_rate * t
    att["q"] = np.column_stack((np.cos(yaw / 2), np.zeros((len(t), 2)), np.sin(yaw / 2)))
    w_ = ULogWriter(start_us=10_000)
    w_.data(tp.VEHICLE_LOCAL_POSITION, lp)
    w_.data(tp.VEHICLE_ATTITUDE, att)
    return w_.write(path)


def test_the_fit_gives_the_path_and_its_derivatives_up_to_snap_in_enu(tmp_path):
    log = _synthetic(tmp_path / "s.ulg")
    traj = from_spec(f"ulog:{log},start=2,end=18")
    assert traj.duration_s == pytest.approx(16.0) and traj.name == "ulog:s.ulg"
    for s in (3.0, 7.5, 12.0):                     # inside, away from the window's ends
        t = s + 2.0
        ref = traj.sample(s)
        a, w = 1.0, W
        # ENU: x = East = y_NED, y = North = x_NED, z = Up = -z_NED; shifted so that sample(0) is (0, 0, 2)
        p_log = lambda tt: np.array([0.3 * tt, a * math.sin(w * tt), 1.0 + 0.5 * (1 - math.cos(w * tt))])
        np.testing.assert_allclose(ref.p_enu, p_log(t) - p_log(2.0) + (0, 0, 2), atol=2e-3)
        np.testing.assert_allclose(ref.v_enu, [0.3, a * w * math.cos(w * t), 0.5 * w * math.sin(w * t)], atol=3e-3)
        np.testing.assert_allclose(ref.a_enu, [0, -a * w**2 * math.sin(w * t), 0.5 * w**2 * math.cos(w * t)],
                                   atol=5e-3)
        np.testing.assert_allclose(ref.jerk_enu, [0, -a * w**3 * math.cos(w * t), -0.5 * w**3 * math.sin(w * t)],
                                   atol=1e-2)
        np.testing.assert_allclose(ref.snap_enu, [0, a * w**4 * math.sin(w * t), -0.5 * w**4 * math.cos(w * t)],
                                   atol=2e-2)
        assert ref.yaw == pytest.approx(math.pi / 2 - 0.2 * t, abs=2e-3)      # ENU yaw of NED yaw 0.2 t
        assert ref.yaw_rate == pytest.approx(-0.2, abs=2e-3) and abs(ref.yaw_acc) < 5e-3
    assert traj.fit_rms_m() < 2e-3


def test_the_path_starts_at_the_hover_point_or_where_asked(tmp_path):
    log = _synthetic(tmp_path / "s.ulg")
    np.testing.assert_allclose(from_spec(f"ulog:{log}").sample(0.0).p_enu, (0, 0, 2), atol=1e-12)
    np.testing.assert_allclose(from_spec(f"ulog:{log},x=1,y=-1,z=3").sample(0.0).p_enu, (1, -1, 3), atol=1e-12)
    traj = from_spec(f"ulog:{log}")             # default window: higher than 0.3 m above the first sample
    assert 1.9 < traj.duration_s < 20.0
    end = traj.sample(traj.duration_s + 5.0)
    assert np.all(end.v_enu == 0) and np.all(end.a_enu == 0)   # held still after the path


def test_a_too_aggressive_path_is_refused_with_time_and_tilt(tmp_path):
    log = _synthetic(tmp_path / "fast.ulg", amplitude_m=2.0, w=3.0)   # 18 m/s^2 sideways: 61 deg of tilt
    with pytest.raises(TrajectoryError, match=r"fast\.ulg \[2\.00, 18\.00\] s: too aggressive to fly: at t = "
                                              r"[\d.]+ s it needs \d+ deg of tilt"):
        from_spec(f"ulog:{log},start=2,end=18")


@pytest.mark.parametrize("spec, message", [
    ("ulog:", "ulog needs a log file"),
    ("ulog:{log},start=5,end=3", "start=5, end=3: must satisfy"),
    ("ulog:{log},speed=2", "speed: unknown option for ulog"),
    ("ulog:{log},knot=0", "knot=0: must be a positive number"),
    ("ulog:{missing}", "no such file"),
])
def test_bad_specs_are_one_line_errors(tmp_path, spec, message):
    log = _synthetic(tmp_path / "s.ulg")
    with pytest.raises(TrajectoryError, match=re.escape(message)):
        from_spec(spec.format(log=log, missing=tmp_path / "none.ulg"))


def test_a_log_that_never_climbs_needs_a_window():
    hardware = SITL.with_name("sample_log_small.ulg")             # a landing: it only descends
    with pytest.raises(TrajectoryError, match="never rises 0.3 m above its first sample; choose the part"):
        from_spec(f"ulog:{hardware}")
    assert from_spec(f"ulog:{hardware},start=0.5,end=6").duration_s == pytest.approx(5.5)


def test_adaptive_mrise_flies_the_px4_sitl_flights_path():
    traj = from_spec(f"ulog:{SITL}")
    assert traj.fit_rms_m() < 0.02
    WithTakeoff(traj)                                              # reachable from the ground
    params = load_vehicle("os4")
    res = simulate(AdaptiveMrise(params, load_gains("amrise")), traj, true_params=params.scaled(mass=0.1),
                   duration_s=traj.duration_s, control_dt=0.004, windows=((0.0, traj.duration_s),))
    flown = np.column_stack([np.interp(traj.logged_t, res.t, res.x[:, 0, i]) for i in range(3)])
    rms = float(np.sqrt(np.mean(np.sum((flown - traj.logged_p_enu) ** 2, axis=1))))
    assert rms < 0.03, rms          # against the logged samples (fit error included)
