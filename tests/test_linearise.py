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
