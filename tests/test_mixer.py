"""Control allocation: exact inverse, yaw-first desaturation, saturation flag, PX4 normalisation."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_plant.mixer import Mixer, MixerError
from sitl_plant.params import load_vehicle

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
    thrust, torque = np.array([OS4.weight_n]), np.array([[3.0, 0.0, 0.05]])
    u, sat = mixer.motor_speeds(thrust, torque)
    thrust2, torque2 = mixer.wrench(u)
    assert sat[0]
    assert thrust2[0] == pytest.approx(thrust[0], rel=1e-12)   # hover thrust is below the top: kept
    assert 0.5 < torque2[0, 0] < 3.0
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
    mixer = Mixer(OS4)
    rng = np.random.default_rng(1)
    thrust, torque = rng.uniform(0.0, 10.0, 8), rng.uniform(-1.0, 1.0, (8, 3))
    controls = mixer.normalise(thrust, torque)
    thrust2, torque2 = mixer.denormalise(controls)
    np.testing.assert_allclose(thrust2, thrust, rtol=1e-14)
    np.testing.assert_allclose(torque2, torque, rtol=1e-14)
    # os4: 2 l K_T u_max^2 = 1.76 N m (the brief's number), thrust scale 4 K_T u_max^2 = max thrust.
    assert mixer.torque_scale_nm[0, 0] == pytest.approx(1.763755)
    assert mixer.thrust_scale_n[0] == pytest.approx(OS4.max_thrust_n)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6))
def test_normalised_path_equals_physical_path_when_nominal_is_true(t, r, p, y):
    mixer = Mixer(LUUK)
    thrust, torque = mixer.denormalise(np.array([[r, p, y, t]]))
    u1, sat1 = mixer.motor_speeds(thrust, torque)
    u2, sat2 = mixer.motor_speeds_from_normalised(mixer.normalise(thrust, torque))
    np.testing.assert_allclose(u1, u2, rtol=1e-12, atol=1e-9)
    assert sat1[0] == sat2[0]


def test_geometry_only_mixing_matches_the_inverse():
    mixer = Mixer(OS4)
    r, p, y, t = 0.1, -0.05, 0.02, 0.5
    u, _ = mixer.motor_speeds_from_normalised(np.array([[r, p, y, t]]))
    s = (u[0] / OS4.motor_speed_max_rad_s) ** 2
    np.testing.assert_allclose(s, [t + p + y, t - r - y, t - p + y, t + r - y], rtol=1e-12)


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
