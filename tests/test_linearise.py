"""The full closed loop linearised about hover from the real controller and plant code (offboard.analysis)."""
import numpy as np
import pytest

from offboard.analysis.linearise import HoverLoop, hover_reference, linearise
from offboard.controllers.gains import load_gains
from offboard.controllers.registry import make_controller
from offboard.sim.simulate import simulate
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")
SATURATED = dict(lambda1_0=0.0, lambda2_0=0.0, alpha_f=0.0, alpha_tau=0.0)   # the tanh terms' linear part off


class _StepInX:
    """Hover at HOVER_ENU_M, the reference 1 mm further east from t = 0.1 s (small against the boundary layer:
    eta1 ~ k1 k2 1 mm = 0.0125 m/s^2 << 1 / kappa1)."""

    name, duration_s = "step", None

    def __init__(self, size_m: float = 1e-3) -> None:
        self.size = size_m

    def sample(self, t: float):
        ref = hover_reference()
        if t >= 0.1:
            ref.p_enu = ref.p_enu + np.array([self.size, 0.0, 0.0])
        return ref


def test_hover_is_a_fixed_point_of_the_real_loop():
    lin = linearise(HoverLoop(load_gains("amrise"), NOMINAL))[0]
    assert lin.residual < 1e-9 and lin.a.shape == (32, 32)
    assert lin.spectral_radius < 1.0


def test_slowest_pole_matches_the_decay_of_a_simulated_small_step():
    lin = linearise(HoverLoop(load_gains("amrise"), NOMINAL))[0]
    slowest = lin.slowest
    assert slowest.real < 0
    res = simulate(make_controller("amrise", NOMINAL), _StepInX(), true_params=NOMINAL, duration_s=6.0,
                   windows=((0.0, 6.0),), signals_every=0)
    err = np.abs(res.p[:, 0, 0] - 1e-3)
    # envelope: the largest error in each 0.5 s window from 2.5 s on, where the slowest mode dominates
    edges = np.arange(2.5, 6.01, 0.5)
    peaks = [err[(res.t >= a) & (res.t < b)].max() for a, b in zip(edges[:-1], edges[1:])]
    rate = np.polyfit(edges[:-1], np.log(peaks), 1)[0]
    assert rate == pytest.approx(slowest.real, rel=0.10), (rate, slowest)


def test_papers_gains_are_stable_only_while_the_tanh_terms_act_linearly():
    paper = load_gains("amrise_paper")
    small = linearise(HoverLoop(paper, NOMINAL))[0]
    assert small.slowest.real < 0                        # lambda_hat_2(0) kappa2 = 60 on top of alpha2 + 1 = 6
    assert abs(small.slowest.imag) > 40                  # ... a barely damped attitude pair (zeta ~ 0.03)
    for alpha2 in (5.0, 6.0):                            # 6 passes the per-loop Routh test (6 + 1 > 6.21)
        sat = linearise(HoverLoop(paper.with_overrides(alpha2=alpha2, **SATURATED), NOMINAL))[0]
        assert sat.slowest.real > 1.0 / 1.38, alpha2     # e-folds well within the 1.38 s it takes to diverge
    ours = load_gains("amrise")
    assert linearise(HoverLoop(ours.with_overrides(**SATURATED), NOMINAL))[0].slowest.real < 0


def test_the_sensor_delay_is_in_the_loop_and_its_growth_rate_is_the_simulated_one():
    """With one control period of sensor delay (the realistic protocol's) the delayed sample is a state of the
    map, hover stays a fixed point, and the linear part on the longest-lag vehicle of +-30 % (37.1 ms) grows at
    the rate the delayed linearisation predicts (+1.38 1/s), not the delay-free one (+0.28 1/s)."""
    from offboard.analysis.linearise import with_motor_lag
    from offboard.sim.sensors import SensorConfig
    delayed = SensorConfig(delay_steps=1)
    slow = with_motor_lag(NOMINAL, 0.0371)
    gains = load_gains("amrise").with_overrides(**SATURATED)
    lin = linearise(HoverLoop(gains, NOMINAL, sensors=delayed), [slow])[0]
    assert lin.a.shape == (50, 50) and lin.residual < 1e-9
    free = linearise(HoverLoop(gains, NOMINAL), [slow])[0]
    assert lin.slowest.real > 1.0 > free.slowest.real > 0.0
    res = simulate(make_controller("amrise", NOMINAL, **SATURATED), _StepInX(1e-4), true_params=slow,
                   duration_s=6.0, sensors=delayed, windows=((0.0, 6.0),), signals_every=0)
    err = np.abs(res.p[:, 0, 0] - 1e-4)
    edges = np.arange(3.5, 6.01, 0.5)                     # where the growing 4.7 Hz mode dominates
    peaks = [err[(res.t >= a) & (res.t < b)].max() for a, b in zip(edges[:-1], edges[1:])]
    rate = np.polyfit(edges[:-1], np.log(peaks), 1)[0]
    assert rate == pytest.approx(lin.slowest.real, rel=0.15), (rate, lin.slowest)


def test_the_lag_range_check_and_the_caps():
    """offboard.analysis.loop_stability: the lag range of the uncertainty model, the shipped gains unstable at
    its ends at one period of delay (issue 25 item 1), and caps that keep the small-signal loop stable."""
    from offboard.analysis.loop_stability import check_loop, lambda_caps, motor_lag_range_s, worst_real
    from offboard.sim.protocol import get_protocol
    from sitl_plant.uncertainty import sample_uncertainty
    lo, hi = motor_lag_range_s(NOMINAL, 0.3)
    assert lo == pytest.approx(0.02 * 0.7 / 1.3) and hi == pytest.approx(0.02 * 1.3 / 0.7)
    drawn = [p.motor_time_constant_s for p in sample_uncertainty(NOMINAL, 0.3, 400, 5)[0]]
    assert lo <= min(drawn) and max(drawn) <= hi and min(drawn) < 1.1 * lo and max(drawn) > 0.9 * hi
    sensors = get_protocol("realistic").sensors
    shipped = check_loop(load_gains("amrise"), NOMINAL, level=0.3, sensors=sensors)
    assert not shipped.ok and shipped.delay_steps == 1 and "10.8-37.1 ms" in shipped.message()
    robust = load_gains("amrise").with_overrides(k3=3.0, k4=3.0, alpha2=40.0, kappa1=1.0, lambda2_0=0.02)
    assert check_loop(robust, NOMINAL, level=0.3, sensors=sensors).ok
    cap1, cap2 = lambda_caps(robust, NOMINAL, level=0.3, sensors=sensors)
    assert 0.0 < cap2 < 0.1 and cap1 > 1.0
    lags = [lo, 0.02, hi]
    at = robust.with_overrides(lambda1_max=np.inf, lambda2_max=np.inf)
    assert np.max(worst_real(at.with_overrides(lambda1_0=cap1, lambda2_0=cap2), NOMINAL, lags, sensors)) < 0
    assert np.max(worst_real(at.with_overrides(lambda1_0=cap1, lambda2_0=cap2 + 0.05), NOMINAL, lags, sensors)) > 0


def test_a_refusal_at_the_short_lag_end_is_a_buzz_in_flight():
    """The gate's verdict is physical, not only a sign of an eigenvalue: the tuned attitude loop of issue 25's
    regeneration with alpha2 raised from 33.6 to 45 tracks the helix as well in flight (position RMS unchanged),
    which no objective of position error sees; the full loop says it is unstable at the shortest lag of +-30 %
    (10.8 ms, linear part about +14 1/s), and a realistic hover of that vehicle shows it: body-rate RMS ten times
    the accepted gains', the rotors oscillating by +-16 rad/s, the mixer saturating."""
    from offboard.analysis.linearise import with_motor_lag
    from offboard.analysis.loop_stability import check_loop
    from offboard.sim.protocol import get_protocol
    from offboard.trajectories.spec import from_spec
    sensors = get_protocol("realistic").sensors
    accepted = dict(k1=5.85212964778, k2=4.0055917224, alpha1=4.28533110832, alpha_f=0.22222222222222224,
                    kappa1=2.60226802393, lambda1_0=0.107069, lambda1_max=0.937, k3=6.04989891042,
                    k4=4.09708471383, alpha2=33.62, alpha_tau=0.423695005737, kappa2=23.4320975723,
                    lambda2_0=0.0103506, lambda2_max=0.249)
    short = with_motor_lag(NOMINAL, 0.0108)
    runs = {}
    for alpha2 in (33.62, 45.0):
        gains = load_gains("amrise").with_overrides(**{**accepted, "alpha2": alpha2})
        check = check_loop(gains, NOMINAL, level=0.3, sensors=sensors)
        res = simulate(make_controller("amrise", NOMINAL, **{**accepted, "alpha2": alpha2}), from_spec("hover"),
                       true_params=short, duration_s=6.0, sensors=sensors, seed=5, windows=((2.0, 6.0),),
                       record_every=1, signals_every=0)
        rotors = res.x[res.t > 2.0, 0, 13:17].std(axis=0)
        runs[alpha2] = (check, next(iter(res.metrics.values()))["rate_rms_rad/s"][0], rotors.min(),
                        res.metrics["run"]["saturated_s"][0])
    (ok, rate_ok, rotor_ok, sat_ok), (bad, rate_bad, rotor_bad, sat_bad) = runs[33.62], runs[45.0]
    assert ok.ok and not bad.ok and max(bad.linear) > 5.0
    assert rate_bad > 5.0 * rate_ok and rotor_bad > 5.0 * rotor_ok > 0.0, runs
    assert sat_ok == 0.0 < sat_bad


def test_the_batched_attitude_conversions_give_the_row_wise_bits():
    """The rotation-vector <-> quaternion conversions and the controller's command-filter start work on a whole
    batch (the gate's speed); each row must come out as the formula gives it for that row alone, bit for bit, or
    the tuner's gate (and its tuned files) would move with the batch's size."""
    from offboard.analysis.linearise import _quat_from_rotvec, _rotvec_from_quat
    from offboard.controllers.amrise import command_filter_start, thrust_attitude
    rng = np.random.default_rng(3)
    r = np.vstack([np.zeros(3), [1e-6, 0.0, 0.0], rng.normal(size=(40, 3)) * 0.3])
    q = _quat_from_rotvec(r)
    for ri, qi in zip(r, q):
        angle = float(np.linalg.norm(ri))
        one = (np.array([1.0, 0.0, 0.0, 0.0]) if angle == 0.0
               else np.r_[np.cos(0.5 * angle), np.sin(0.5 * angle) * ri / angle])
        assert np.array_equal(qi, one)
    assert np.array_equal(_rotvec_from_quat(-q), _rotvec_from_quat(q))              # q and -q: one attitude
    np.testing.assert_allclose(_rotvec_from_quat(q), r, rtol=0, atol=1e-15)
    fv = np.array([[0.0, 0.0, 9.81], [0.4, -0.2, 9.0], [30.0, 0.0, 1.0]])          # the last one tilt-limited
    jerk = np.array([0.3, -0.1, 0.2])
    start = command_filter_start(fv, jerk, 0.4, 0.7, 1.0, 2.0, 1e-4)
    for row, f in zip(start, fv):
        now = thrust_attitude(*f, 0.4, 1.0, 2.0)
        ahead = thrust_attitude(*(f + 1e-4 * jerk), 0.4 + 1e-4 * 0.7, 1.0, 2.0)
        assert np.array_equal(row, [now[4], (ahead[4] - now[4]) / 1e-4, now[5], (ahead[5] - now[5]) / 1e-4])
