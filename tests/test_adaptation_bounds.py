"""The lambda-hat projection: the three run-aways of issue 15 stay inside [lambda_min, lambda_max], and the shipped
caps are the lag-limited loop-gain bound (offboard.controllers.gain_checks.lambda_max_lag_limited)."""
import math

import numpy as np
import pytest

from offboard.controllers.gain_checks import lambda_max_lag_limited
from offboard.controllers.gains import load_gains
from offboard.controllers.registry import make_controller
from offboard.sim.sensors import SensorConfig
from offboard.sim.simulate import simulate
from offboard.trajectories.spec import from_spec
from sitl_plant.disturbances import paper_sinusoid
from sitl_plant.uncertainty import sample_uncertainty
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")


def test_shipped_caps_are_the_lag_limited_bound_rounded_down():
    g = load_gains("amrise")
    lam1, lam2 = lambda_max_lag_limited(g, NOMINAL)   # 5 ms gyro filter, half a 2 ms control period
    assert g.lambda1_max <= lam1 < g.lambda1_max + 0.01 and g.lambda2_max <= lam2 < g.lambda2_max + 0.01
    assert g.lambda1_min == g.lambda2_min == 0.0
    # the paper's law has no projection
    assert load_gains("amrise_paper").lambda1_max == math.inf


def _lambda_range(duration_s=30.0, disturbance=None, sensors=SensorConfig(), params=NOMINAL, **overrides):
    ctrl = make_controller("amrise", NOMINAL, **overrides)
    res = simulate(ctrl, from_spec("helix"), true_params=params, duration_s=duration_s, disturbance=disturbance,
                   sensors=sensors, record_every=0, signals_every=5)
    lam1, lam2 = res.signals["lambda_hat_1"], res.signals["lambda_hat_2"]
    return ctrl.gains, lam1, lam2, res


@pytest.mark.parametrize("case", ["beta1_10", "beta1_3_with_2n", "gyro_noise"])
def test_lambda_hat_stays_within_its_bounds(case):
    # issue 15, without the projection: beta1 = 10 diverged (lambda_hat_1 ~3000); beta1 = 3 with 2 N drove it to
    # ~250 and 111 cm RMS; 0.01 rad/s of gyro noise raised lambda_hat_2 from 2 to 7 in 30 s
    kw = {"beta1_10": dict(beta1=10.0),
          "beta1_3_with_2n": dict(beta1=3.0, disturbance=paper_sinusoid(2.0, 15.0),
                                  params=sample_uncertainty(NOMINAL, 0.1, 1, 1)[0][0]),
          "gyro_noise": dict(sensors=SensorConfig(gyro_noise_std_rad_s=0.01))}[case]
    g, lam1, lam2, res = _lambda_range(**kw)
    assert np.all(np.isfinite(lam1)) and np.all(np.isfinite(lam2))
    assert g.lambda1_min <= lam1.min() and lam1.max() <= g.lambda1_max
    assert g.lambda2_min <= lam2.min() and lam2.max() <= g.lambda2_max
    assert not res.diverged.any()
    pos_rms = res.metrics["15-30 s"]["pos_rms_m"][0]
    assert pos_rms < 0.1, f"{case}: {pos_rms * 100:.1f} cm RMS 15-30 s"
    if case == "beta1_10":       # the projection is what bounds it: lambda_hat_1 reaches its cap
        assert lam1.max() == pytest.approx(g.lambda1_max)


def test_without_the_cap_beta1_10_runs_away():
    # the same flight with lambda1_max = inf: lambda_hat_1 leaves the cap far behind (the test above is not vacuous)
    _, lam1, _, _ = _lambda_range(duration_s=10.0, beta1=10.0, lambda1_max=math.inf)
    assert np.nanmax(lam1) > 10 * load_gains("amrise").lambda1_max


def test_the_eta2_dead_zone_keeps_lambda_hat_2_off_its_cap_under_imu_noise_at_no_cost():
    """Issue 25 item 5: under PX4 SITL's IMU noise |kappa2 eta2| > 1 on almost every step, so without a dead-zone
    lambda-hat-2 ends at its cap on every axis of a nominal realistic flight; with the shipped dead-zone (3 x the
    measured eta2 noise) it ends below the cap, position RMS unchanged within 0.02 cm."""
    from offboard.sim.protocol import get_protocol
    proto = get_protocol("realistic")
    traj = from_spec("helix:z=2")
    off = proto.offset_s(traj)
    out = {}
    for dz in (0.0, None):
        over = {} if dz is None else {"deadzone2": dz}
        ctrl = make_controller("amrise", NOMINAL, **over)
        res = simulate(ctrl, traj, true_params=NOMINAL, duration_s=30.0 + off, sensors=proto.sensors,
                       start=proto.start, windows=((5.0 + off, 30.0 + off),), seed=1, record_every=0,
                       signals_every=0)
        out[dz] = (ctrl.gains, ctrl.lambda_hat()["lambda_hat_2"][0], next(iter(res.metrics.values()))["pos_rms_m"][0])
    g, lam_off, rms_off = out[0.0]
    g_dz, lam_on, rms_on = out[None]
    assert g_dz.deadzone2 > 0 and g.deadzone2 == 0.0
    assert np.all(lam_off >= g.lambda2_max - 1e-12)                   # without: at the cap on every axis
    assert np.all(lam_on < g_dz.lambda2_max)                          # with: below it on every axis
    assert abs(rms_on - rms_off) < 2e-4
