"""Command filter and dirty derivative: analytic responses."""
import math

import numpy as np
import pytest

from offboard.controllers.filters import CommandFilter, DirtyDerivative, dirty_derivative_step, second_order_step

DT = 2e-3


def test_command_filter_passes_a_ramp_with_lag_2_zeta_over_omega_n():
    wn, zeta, slope = 40.0, 1.0, 0.3
    f = CommandFilter(1, 1, wn, zeta)
    for k in range(1, 1001):   # 2 s: the transient (e^-80) is long gone
        out = f.step(np.array([[slope * k * DT]]), DT)
    t = 1000 * DT
    # each step holds the input at the step's end (as the controller does), half a step ahead on average
    lag = 2 * zeta / wn - DT / 2
    assert out[0, 0, 0] == pytest.approx(slope * (t - lag), abs=1e-6)
    assert out[0, 0, 1] == pytest.approx(slope, rel=1e-3)
    # the staircase input leaves an acceleration ripple of at most w_n^2 slope DT / 2 around zero
    assert abs(out[0, 0, 2]) <= wn * wn * slope * DT / 2


def test_command_filter_step_matches_critically_damped_response():
    wn = 40.0
    x, xd = 0.0, 0.0
    for k in range(1, 101):
        x, xd, xdd = second_order_step(x, xd, 1.0, DT, wn, 1.0)
        t = k * DT
        assert x == pytest.approx(1.0 - (1.0 + wn * t) * math.exp(-wn * t), abs=1e-6)
        assert xd == pytest.approx(wn * wn * t * math.exp(-wn * t), abs=1e-4)
        assert xdd == pytest.approx(wn * wn * (1.0 - x) - 2.0 * wn * xd)


def test_command_filter_batch_channels_are_independent_and_reset():
    f = CommandFilter(2, 2, 40.0, 0.7)
    f.reset(np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([[1.0, 0.0], [0.0, 0.0]]))
    out = f.step(np.array([[0.1, 0.2], [0.3, 0.4]]), DT)
    assert out[0, 0, 0] > 0.1                    # its initial rate carries it on
    assert out[0, 1, 0] == pytest.approx(0.2)    # at rest on its input: stays
    assert out[1, :, 0] == pytest.approx([0.3, 0.4])


def test_dirty_derivative_is_exact_for_piecewise_linear_input():
    tau, slope = 0.005, 2.0
    y = 0.0
    for k in range(1, 51):
        y = dirty_derivative_step(y, slope * (k - 1) * DT, slope * k * DT, DT, tau)
        # s/(tau s + 1) of a ramp: slope (1 - e^(-t/tau)), sampled exactly
        assert y == pytest.approx(slope * (1.0 - math.exp(-k * DT / tau)), rel=1e-12)


def test_dirty_derivative_of_a_sine_has_first_order_gain_and_phase():
    tau, w = 0.005, 10.0
    d = DirtyDerivative(1, tau)
    d.reset([0.0])
    dt = 1e-4
    ts = np.arange(1, 20001) * dt
    ys = np.array([d.step([math.sin(w * t)], dt)[0] for t in ts])
    gain, phase = w / math.hypot(1.0, w * tau), math.pi / 2 - math.atan(w * tau)
    expected = gain * np.sin(w * ts + phase)
    late = ts > 1.0
    assert np.max(np.abs(ys[late] - expected[late])) < 2e-3 * gain


def test_filters_reject_bad_constants():
    with pytest.raises(ValueError, match="omega_n"):
        CommandFilter(1, 1, 0.0, 1.0)
    with pytest.raises(ValueError, match="tau_s"):
        DirtyDerivative(1, 0.0)
