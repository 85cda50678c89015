"""Control allocation: exact inverse, yaw-first desaturation, saturation flag, PX4 normalisation (output space)."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_plant.vehicle.mixer import Mixer, MixerError
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.px4_control import hover_thrust_normalised

OS4 = load_vehicle("os4")
LUUK = load_vehicle("luukkonen")
PARAM_SETS = [OS4, LUUK, OS4.scaled(thrust_coeff=0.1, arm_length=-0.1, yaw_drag_coeff=0.15)]


@pytest.mark.parametrize("params", PARAM_SETS, ids=lambda p: p.name)
def test_inverse_times_matrix_is_identity(params):
    mixer = Mixer(params)
    np.testing.assert_allclose(mixer.M_inv @ mixer.M, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(mixer.M @ mixer.M_inv, np.eye(4), atol=1e-12)


def test_matrix_rows_follow_the_paper():
    kt, kd, arm = OS4.thrust_coeff_n_s2_per_rad2, OS4.yaw_drag_coeff_nm_s2_per_rad2, OS4.arm_length_m
    u = np.array([[200.0, 210.0, 220.0, 230.0]])
    thrust, torque = Mixer(OS4).wrench(u)
    s = u[0] ** 2
    assert thrust[0] == pytest.approx(kt * s.sum())
    assert torque[0, 0] == pytest.approx(arm * kt * (s[3] - s[1]))   # rotor 4 at +y lifts the left side
    assert torque[0, 1] == pytest.approx(arm * kt * (s[0] - s[2]))   # rotor 1 at -x lifts the tail: nose down
    assert torque[0, 2] == pytest.approx(kd * (s[0] - s[1] + s[2] - s[3]))
    np.testing.assert_allclose(Mixer(OS4).M @ s, [thrust[0], *torque[0]], rtol=1e-12)


@pytest.mark.parametrize("params", [OS4, LUUK], ids=lambda p: p.name)
def test_hover_thrust_gives_the_analytic_hover_speed(params):
    u, sat = Mixer(params).motor_speeds(np.array([params.weight_n]), np.zeros((1, 3)))
    np.testing.assert_allclose(u, np.full((1, 4), params.hover_motor_speed_rad_s), rtol=1e-12)
    assert not sat[0]


@settings(max_examples=200, deadline=None)
@given(st.floats(0.3, 1.7), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.05, 0.05))
def test_feasible_wrench_is_realised_exactly(thrust_w, roll_nm, pitch_nm, yaw_nm):
    mixer = Mixer(OS4)
    thrust, torque = np.array([thrust_w * OS4.weight_n]), np.array([[roll_nm, pitch_nm, yaw_nm]])
    u, sat = mixer.motor_speeds(thrust, torque)
    u2_exact = mixer.M_inv @ np.array([thrust[0], *torque[0]])
    if np.all((u2_exact >= 0.0) & (u2_exact <= OS4.motor_speed_max_rad_s ** 2)):
        thrust2, torque2 = mixer.wrench(u)
        np.testing.assert_allclose(thrust2, thrust, rtol=1e-9)
        np.testing.assert_allclose(torque2, torque, atol=1e-9)
        assert not sat[0]
    else:
        assert sat[0]
    assert np.all((u >= 0.0) & (u <= OS4.motor_speed_max_rad_s))


def test_yaw_is_desaturated_first_keeping_thrust_roll_and_pitch():
    mixer = Mixer(OS4)
    thrust, torque = np.array([1.2 * OS4.weight_n]), np.array([[0.2, -0.15, 0.3]])  # yaw far beyond authority
    u, sat = mixer.motor_speeds(thrust, torque)
    thrust2, torque2 = mixer.wrench(u)
    assert sat[0]
    assert thrust2[0] == pytest.approx(thrust[0], rel=1e-12)
    np.testing.assert_allclose(torque2[0, :2], torque[0, :2], rtol=1e-12)
    assert 0.0 < torque2[0, 2] < torque[0, 2]
    assert np.isclose(u.max(), OS4.motor_speed_max_rad_s) or np.isclose(u.min(), 0.0)  # yaw used to the limit


def test_roll_beyond_authority_keeps_thrust_and_roll_sign_drops_yaw():
    mixer = Mixer(OS4)
    # Roll alone spans more than the motor range, so thrust may stay only up to the middle of the band (s = 1/2).
    thrust, torque = np.array([0.45 * OS4.max_thrust_n]), np.array([[3.0, 0.0, 0.05]])
    u, sat = mixer.motor_speeds(thrust, torque)
    thrust2, torque2 = mixer.wrench(u)
    assert sat[0]
    assert thrust2[0] == pytest.approx(thrust[0], rel=1e-12)   # below the middle of the band: kept
    assert 0.5 < torque2[0, 0] < 3.0
    # os4 hovers at s = 0.57, above the middle: thrust comes down to it rather than losing roll.
    u, _ = mixer.motor_speeds(np.array([OS4.weight_n]), torque)
    assert mixer.wrench(u)[0][0] == pytest.approx(0.5 * OS4.max_thrust_n, rel=1e-12)
    assert torque2[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_thrust_is_lowered_not_raised_to_keep_roll_authority():
    mixer = Mixer(OS4)
    # Near full thrust: roll would push motor 4 past u_max, so thrust gives way and roll is kept.
    thrust, torque = np.array([0.95 * OS4.max_thrust_n]), np.array([[0.3, 0.0, 0.0]])
    u, sat = mixer.motor_speeds(thrust, torque)
    thrust2, torque2 = mixer.wrench(u)
    assert sat[0]
    assert thrust2[0] < thrust[0]
    assert torque2[0, 0] == pytest.approx(0.3, rel=1e-12)
    # Near zero thrust: a roll demand does not raise thrust, it is scaled instead.
    thrust, torque = np.array([0.05 * OS4.max_thrust_n]), np.array([[0.3, 0.0, 0.0]])
    u, sat = mixer.motor_speeds(thrust, torque)
    thrust2, torque2 = mixer.wrench(u)
    assert sat[0]
    assert thrust2[0] == pytest.approx(thrust[0], rel=1e-12)
    assert 0.0 < torque2[0, 0] < 0.3


def test_thrust_beyond_the_motors_is_clipped_and_flagged():
    u, sat = Mixer(OS4).motor_speeds(np.array([2.0 * OS4.max_thrust_n, -1.0]), np.zeros((2, 3)))
    np.testing.assert_allclose(u[0], OS4.motor_speed_max_rad_s)
    np.testing.assert_allclose(u[1], 0.0)
    assert sat.all()


def test_normalise_denormalise_round_trip_and_scales():
    """normalise gives the PX4 controls of the physical allocation's motor speeds; denormalise their wrench."""
    mixer = Mixer(OS4)
    rng = np.random.default_rng(1)
    thrust, torque = rng.uniform(0.0, 12.0, 64), rng.uniform(-0.4, 0.4, (64, 3)) * [1.0, 1.0, 0.1]
    controls = mixer.normalise(thrust, torque)
    u_phys, sat = mixer.motor_speeds(thrust, torque)
    np.testing.assert_allclose(mixer.motor_speeds_from_normalised(controls)[0], u_phys, rtol=1e-12, atol=1e-9)
    thrust2, torque2 = mixer.denormalise(controls)
    real_thrust, real_torque = mixer.wrench(u_phys)
    np.testing.assert_allclose(thrust2, real_thrust, rtol=1e-12)
    np.testing.assert_allclose(torque2, real_torque, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(thrust2[~sat], thrust[~sat], rtol=1e-12)     # feasible: exactly the wrench asked
    np.testing.assert_allclose(torque2[~sat], torque[~sat], rtol=1e-10, atol=1e-12)
    assert 10 < (~sat).sum() < 64
    # os4 (u_max 300 rad/s): physical scales 2 l K_T u_max^2 = 1.296 N m, 4 K_T u_max^2 = max thrust 11.27 N.
    assert mixer.torque_scale_nm[0, 0] == pytest.approx(1.29582)
    assert mixer.thrust_scale_n[0] == pytest.approx(OS4.max_thrust_n)


@pytest.mark.parametrize("params", [OS4, LUUK], ids=lambda p: p.name)
def test_px4_normalised_hover_is_sqrt_of_the_weight_over_the_maximum_thrust(params):
    """PX4 SITL semantics: rotor speed linear in the output, so hover at sqrt(m g / (4 K_T u_max^2))."""
    mixer = Mixer(params)
    hover = np.sqrt(params.weight_n / params.max_thrust_n)
    controls = mixer.normalise(np.array([params.weight_n]), np.zeros((1, 3)))
    np.testing.assert_allclose(controls, [[0.0, 0.0, 0.0, hover]], atol=1e-12)
    assert hover_thrust_normalised(params) == pytest.approx(hover, rel=1e-12)
    assert mixer.normalised_thrust(np.array([params.weight_n]))[0] == pytest.approx(hover, rel=1e-12)
    u, _ = mixer.motor_speeds_from_normalised(controls)
    np.testing.assert_allclose(u, params.hover_motor_speed_rad_s, rtol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6))
def test_normalised_path_equals_physical_path_when_nominal_is_true(t, r, p, y):
    mixer = Mixer(LUUK)
    thrust, torque = mixer.denormalise(np.array([[r, p, y, t]]))
    u1, _ = mixer.motor_speeds(thrust, torque)
    u2, sat2 = mixer.motor_speeds_from_normalised(mixer.normalise(thrust, torque))
    np.testing.assert_allclose(u1, u2, rtol=1e-12, atol=1e-9)
    assert not sat2[0]                       # normalise's controls are already within the motors' range


def test_geometry_only_mixing_is_linear_in_the_outputs():
    """PX4's MultirotorMixer: out_i = t + p + y, t - r - y, t - p + y, t + r - y; motor speed u_max out_i."""
    mixer = Mixer(OS4)
    r, p, y, t = 0.1, -0.05, 0.02, 0.5
    u, sat = mixer.motor_speeds_from_normalised(np.array([[r, p, y, t]]))
    np.testing.assert_allclose(u[0] / OS4.motor_speed_max_rad_s, [t + p + y, t - r - y, t - p + y, t + r - y],
                               rtol=1e-12)
    assert not sat[0]
    np.testing.assert_allclose(mixer.realised_normalised(u), [[r, p, y, t]], rtol=1e-12)


def test_output_space_desaturation_keeps_roll_and_lowers_thrust():
    """The same yaw-first, thrust-down-only kernel on outputs in [out_min, 1]: out_min = u_min / u_max."""
    params = dataclasses.replace(OS4, motor_speed_min_rad_s=60.0)            # out_min = 0.2
    mixer = Mixer(params)
    u, sat = mixer.motor_speeds_from_normalised(np.array([[0.2, 0.0, 0.3, 0.9], [0.0, 0.0, 0.0, 0.0]]))
    out = u / params.motor_speed_max_rad_s
    assert sat.all()
    assert out[0].max() == pytest.approx(1.0) and 0.5 * (out[0, 3] - out[0, 1]) == pytest.approx(0.2)
    assert out[0].mean() < 0.9 and abs(0.25 * (out[0, 0] - out[0, 1] + out[0, 2] - out[0, 3])) < 1e-12
    np.testing.assert_allclose(out[1], 0.2)                                   # zero thrust: clipped to u_min


def test_rounding_below_the_lowest_speed_is_clipped_not_nan():
    """Regression: the yaw-fitting early return left s_1 = -3e-17 and u_max sqrt(s_1) was NaN (os4 at 350 rad/s)."""
    mixer = Mixer(dataclasses.replace(OS4, motor_speed_max_rad_s=350.0))
    thrust = np.array([6.411158253887762])
    torque = np.array([[0.3940850037557209, -0.36699733150740727, -0.1232603996800507]])
    u, sat = mixer.motor_speeds(thrust, torque)
    assert np.all(np.isfinite(u)) and np.all(u >= 0.0) and sat[0]
    assert np.all(np.isfinite(mixer.normalise(thrust, torque)))


def _any_size(low: float, high: float):
    """Finite floats over wide ranges, with the moderate range where desaturation branches actually happen."""
    return st.floats(-1e6, 1e6) | st.floats(low, high) | st.floats(-1e-9, 1e-9)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(PARAM_SETS), _any_size(0.0, 15.0), _any_size(-1.0, 1.0), _any_size(-1.0, 1.0),
       _any_size(-0.3, 0.3))
def test_allocation_is_finite_and_in_range_for_any_finite_input(params, thrust, roll, pitch, yaw):
    """Every path returns finite motor speeds within [u_min, u_max] for finite inputs of any size."""
    mixer = Mixer(params)
    u_min, u_max = params.motor_speed_min_rad_s, params.motor_speed_max_rad_s
    u, _ = mixer.motor_speeds(np.array([thrust]), np.array([[roll, pitch, yaw]]))
    assert np.all(np.isfinite(u)) and np.all((u >= u_min) & (u <= u_max)), u
    controls = mixer.normalise(np.array([thrust]), np.array([[roll, pitch, yaw]]))
    assert np.all(np.isfinite(controls)) and np.all(np.isfinite(mixer.denormalise(controls)[1]))
    u, _ = mixer.motor_speeds_from_normalised(np.array([[roll, pitch, yaw, thrust / 15.0]]))
    assert np.all(np.isfinite(u)) and np.all((u >= u_min) & (u <= u_max)), u


def test_true_thrust_coefficient_scales_realised_thrust():
    """Normalised with the nominal K_T, realised with the true one: the actuator uncertainty of the paper."""
    nominal, true = Mixer(OS4), Mixer(OS4.scaled(thrust_coeff=0.1))
    controls = nominal.normalise(np.array([OS4.weight_n]), np.zeros((1, 3)))
    thrust, _ = true.wrench(true.motor_speeds_from_normalised(controls)[0])
    assert thrust[0] == pytest.approx(1.1 * OS4.weight_n, rel=1e-12)


def test_batch_of_parameter_sets_and_shape_errors():
    mixer = Mixer([OS4, LUUK])
    u, sat = mixer.motor_speeds(np.array([OS4.weight_n, LUUK.weight_n]), np.zeros((2, 3)))
    np.testing.assert_allclose(u[:, 0], [OS4.hover_motor_speed_rad_s, LUUK.hover_motor_speed_rad_s])
    assert mixer.M.shape == (2, 4, 4)
    with pytest.raises(MixerError, match="2 parameter sets but 3 vehicles"):
        mixer.motor_speeds(np.ones(3), np.zeros((3, 3)))
    with pytest.raises(MixerError, match=r"expected an \(N, 4\) array"):
        Mixer(OS4).wrench(np.zeros(4))
