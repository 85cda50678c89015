"""PX4-like cascade (sitl_plant.vehicle.px4_control) and its offboard wrapper (offboard.controllers.px4_cascade)."""
import math

import numpy as np
import pytest

from offboard.controllers.base import Estimate, Reference
from offboard.controllers.gains import GainsError
from offboard.controllers.px4_cascade import Px4Cascade, Px4CascadeGains, make_px4_cascade
from sitl_plant.model import Plant, hover_state
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.px4_control import (AttitudeGains, AttitudeLoop, PositionGains, PositionLoop, Px4ControlError,
                                            RateGains, RateLoop, hover_thrust_normalised)
from sitl_plant.vehicle.rotations import euler_from_quat, quat_from_euler, quat_to_rotmat

OS4 = load_vehicle("os4")
LUUK = load_vehicle("luukkonen")
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
NAN3 = np.full(3, np.nan)


def position_step(p_sp, v_sp=NAN3, a_sp=NAN3, yaw_sp=0.0, q=LEVEL, dt=0.01, loop=None):
    loop = loop or PositionLoop(PositionGains(), hover_thrust_normalised(OS4), OS4.gravity_m_s2)
    zero = np.zeros((1, 3))
    return loop, *loop.update(dt, zero, zero, zero, q[None], p_sp, v_sp, a_sp, yaw_sp)


# --- sign conventions ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_positive_rate_error_gives_positive_torque(axis):
    sp = np.zeros((1, 3))
    sp[0, axis] = 0.5
    torque = RateLoop(RateGains()).update(0.002, np.zeros((1, 3)), sp, np.zeros((1, 3)))
    assert torque[0, axis] > 0.0
    assert np.all(torque[0, np.arange(3) != axis] == 0.0)


def test_rate_d_term_opposes_measured_angular_acceleration():
    torque = RateLoop(RateGains()).update(0.002, np.zeros((1, 3)), np.zeros((1, 3)), np.array([[10.0, 0.0, 0.0]]))
    assert torque[0, 0] == pytest.approx(-0.003 * 10.0)


@pytest.mark.parametrize("direction", [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0])])
def test_position_error_tilts_toward_the_target(direction):
    _, thr, q_sp, thrust = position_step(direction)
    body_z = quat_to_rotmat(q_sp[0])[:, 2]
    assert np.dot(thr[0, :2], direction[:2]) > 0.0
    assert np.dot(body_z[:2], direction[:2]) > 0.0
    np.testing.assert_allclose(body_z, thr[0] / thrust[0], atol=1e-12)


def test_position_error_in_x_is_a_positive_pitch_at_zero_yaw():
    _, _, q_sp, _ = position_step(np.array([1.0, 0.0, 0.0]))
    roll, pitch, yaw = euler_from_quat(q_sp[0])
    assert pitch > 0.0 and abs(roll) < 1e-12 and abs(yaw) < 1e-12   # R_y(theta) e3 = (sin theta, 0, cos theta)


def test_climb_error_raises_thrust_and_hover_setpoint_gives_hover_thrust():
    hover = hover_thrust_normalised(OS4)
    _, _, q_sp, thrust = position_step(np.zeros(3))
    assert thrust[0] == pytest.approx(hover, rel=1e-12)
    np.testing.assert_allclose(q_sp[0], LEVEL, atol=1e-12)
    _, _, _, thrust_up = position_step(np.array([0.0, 0.0, 1.0]))
    assert thrust_up[0] > hover


def test_yaw_setpoint_sets_the_heading_and_a_positive_yaw_error_turns_left():
    _, _, q_sp, _ = position_step(np.zeros(3), yaw_sp=0.7)
    assert euler_from_quat(q_sp[0])[2] == pytest.approx(0.7)
    rates = AttitudeLoop(AttitudeGains()).update(LEVEL[None], q_sp)
    assert rates[0, 2] > 0.0 and abs(rates[0, 0]) < 1e-12 and abs(rates[0, 1]) < 1e-12


def test_attitude_law_takes_the_short_way_round():
    loop = AttitudeLoop(AttitudeGains(mc_yaw_weight=1.0))
    q = quat_from_euler(0.0, 0.0, math.radians(-170.0))[None]
    q_sp = quat_from_euler(0.0, 0.0, math.radians(170.0))
    rates = loop.update(q, q_sp)
    assert rates[0, 2] < 0.0                                        # -20 deg through 180, not +340
    np.testing.assert_allclose(loop.update(q, -q_sp), rates, atol=1e-12)   # q and -q are the same attitude
    expected = 2.0 * math.sin(math.radians(-10.0)) * 2.8           # 2 sin(err/2) K_yaw
    assert rates[0, 2] == pytest.approx(expected, rel=1e-9)


def test_attitude_roll_error_and_rate_limits():
    loop = AttitudeLoop(AttitudeGains())
    rates = loop.update(LEVEL[None], quat_from_euler(0.2, 0.0, 0.0))
    assert rates[0, 0] == pytest.approx(6.5 * 2.0 * math.sin(0.1), rel=1e-9)
    rates = loop.update(LEVEL[None], quat_from_euler(2.5, 0.0, 0.0))
    assert rates[0, 0] == pytest.approx(math.radians(220.0))


def test_yaw_rate_feed_forward_is_about_the_world_vertical():
    q = quat_from_euler(0.3, 0.0, 0.0)
    rates = AttitudeLoop(AttitudeGains()).update(q[None], q, yaw_rate_ff=1.0)
    np.testing.assert_allclose(rates[0], quat_to_rotmat(q).T @ [0.0, 0.0, 1.0], atol=1e-12)


# --- PX4 details ------------------------------------------------------------------------------------------------
def test_nan_setpoints_follow_px4():
    # Velocity only: no position P term, the velocity setpoint is the feed-forward itself.
    loop, *_ = position_step(NAN3, v_sp=np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(loop.v_sp[0], [1.0, 0.0, 0.0])
    # Position only: velocity setpoint is the P term.
    loop, *_ = position_step(np.array([0.5, 0.0, 0.0]))
    np.testing.assert_allclose(loop.v_sp[0], [0.95 * 0.5, 0.0, 0.0])
    # Acceleration only: it is the acceleration setpoint.
    loop, *_ = position_step(NAN3, a_sp=np.array([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(loop.a_sp[0], [0.0, 2.0, 0.0])


def test_tilt_and_velocity_limits():
    luuk = PositionLoop(PositionGains(), hover_thrust_normalised(LUUK), LUUK.gravity_m_s2)   # hover 0.62
    _, _, q_sp, _ = position_step(np.array([100.0, 0.0, 0.0]), loop=luuk)
    roll, pitch, _ = euler_from_quat(q_sp[0])
    assert pitch == pytest.approx(math.radians(45.0))                # MPC_TILTMAX_AIR
    # os4 hovers at 0.75: at 45 deg the thrust would exceed 1, so vertical priority keeps 0.75 up and cuts xy.
    hover = hover_thrust_normalised(OS4)
    _, _, q_sp, thrust = position_step(np.array([100.0, 0.0, 0.0]))
    assert thrust[0] == pytest.approx(1.0)
    assert euler_from_quat(q_sp[0])[1] == pytest.approx(math.atan2(math.sqrt(1.0 - hover ** 2), hover))
    loop, *_ = position_step(np.array([0.0, 0.0, -100.0]))
    assert loop.v_sp[0, 2] == pytest.approx(-1.5)                  # MPC_Z_VEL_MAX_DN


def test_rate_integrator_is_frozen_towards_a_saturated_side():
    loop = RateLoop(RateGains())
    loop.set_saturation(np.array([[0.6, 0.0, 0.0, 0.5]]), np.array([[0.5, 0.0, 0.0, 0.5]]))  # roll delivered less
    assert loop.sat_pos[0, 0] and not loop.sat_neg[0, 0]
    loop.update(0.01, np.zeros((1, 3)), np.array([[1.0, 1.0, 0.0]]), np.zeros((1, 3)))
    assert loop.rate_int[0, 0] == 0.0 and loop.rate_int[0, 1] > 0.0
    loop.update(0.01, np.zeros((1, 3)), np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, 3)))
    assert loop.rate_int[0, 0] < 0.0                                # unwinding is allowed


def test_gain_validation_is_one_line():
    with pytest.raises(Px4ControlError, match="RateGains: mc_rollrate_p: must be a finite number >= 0"):
        RateLoop(RateGains(mc_rollrate_p=-1.0))
    with pytest.raises(Px4ControlError, match="mc_yaw_weight"):
        AttitudeLoop(AttitudeGains(mc_yaw_weight=1.5))


# --- closed loops on the plant ----------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [OS4, LUUK], ids=lambda p: p.name)
def test_rate_loop_step_settles_on_the_plant(params):
    """PX4's default rate gains with our normalisation close stably on sets A and B (no airframe scale)."""
    mixer, plant = Mixer(params), Plant(params, x0=hover_state(params, position_enu=(0, 0, 5)), ground=False)
    loop, hover = RateLoop(RateGains()), hover_thrust_normalised(params)
    sp, dt, history = np.array([[1.0, -0.5, 0.0]]), 0.002, []
    for _ in range(400):
        omega_dot = plant.derivatives()[:, 10:13]
        torque = loop.update(dt, plant.x[:, 10:13], sp, omega_dot)
        controls = np.concatenate([torque, [[hover]]], axis=1)
        u, _ = mixer.motor_speeds_from_normalised(controls)
        loop.set_saturation(controls, mixer.realised_normalised(u))
        plant.step(u, 2)
        history.append(plant.x[0, 10:13].copy())
    history = np.array(history)
    assert np.all(np.abs(history[150:, :2] - sp[0, :2]) < 0.1 * np.abs(sp[0, :2]))   # within 10 % after 0.3 s
    assert np.all(np.abs(history[:, 0]) < 1.2)                                       # overshoot below 20 %
    np.testing.assert_allclose(history[-1, :2], sp[0, :2], rtol=0.05)


def test_onboard_cascade_holds_a_position_step():
    """PositionLoop -> AttitudeLoop -> RateLoop -> mixer, as the plant runs it for SET_POSITION_TARGET_LOCAL_NED."""
    mixer, plant = Mixer(OS4), Plant(OS4, x0=hover_state(OS4, position_enu=(0, 0, 2)), ground=False)
    pos = PositionLoop(PositionGains(), hover_thrust_normalised(OS4), OS4.gravity_m_s2)
    att, rate, dt = AttitudeLoop(AttitudeGains()), RateLoop(RateGains()), 0.004
    target = np.array([1.0, -1.0, 3.0])
    for _ in range(2500):                                           # 10 s
        xd, x = plant.derivatives(), plant.x
        _, q_sp, thrust = pos.update(dt, x[:, 0:3], x[:, 3:6], xd[:, 3:6], x[:, 6:10], target, NAN3, NAN3, 0.5)
        torque = rate.update(dt, x[:, 10:13], att.update(x[:, 6:10], q_sp), xd[:, 10:13])
        controls = np.concatenate([torque, thrust[:, None]], axis=1)
        u, _ = mixer.motor_speeds_from_normalised(controls)
        rate.set_saturation(controls, mixer.realised_normalised(u))
        plant.step(u, 4)
    np.testing.assert_allclose(plant.x[0, 0:3], target, atol=0.05)
    assert euler_from_quat(plant.x[0, 6:10])[2] == pytest.approx(0.5, abs=0.02)


# --- offboard wrapper -------------------------------------------------------------------------------------------
def hover_estimate(n=1, z=2.0):
    x = hover_state(OS4, n=n, position_enu=(0, 0, z))
    zero = np.zeros((n, 3))
    return Estimate(x[:, 0:3], x[:, 3:6], zero, x[:, 6:10], x[:, 10:13], zero)


def hover_reference(z=2.0):
    zero = np.zeros(3)
    return Reference(np.array([0.0, 0.0, z]), zero, zero, zero, zero, 0.0, 0.0, 0.0)


def test_offboard_cascade_at_the_reference_commands_hover():
    ctrl = Px4Cascade(OS4, Px4CascadeGains.load("px4"), n=3)
    ctrl.reset(3, 0.0, hover_estimate(3), hover_reference())
    cmd = ctrl.update(0.002, hover_estimate(3), hover_reference())
    np.testing.assert_allclose(cmd.thrust_n, OS4.weight_n, rtol=1e-12)
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s, OS4.hover_motor_speed_rad_s, rtol=1e-12)
    np.testing.assert_allclose(cmd.torque_flu_nm, 0.0, atol=1e-15)
    np.testing.assert_allclose(cmd.q_sp_enu_flu, np.tile(LEVEL, (3, 1)), atol=1e-12)
    assert not cmd.saturated.any()
    assert set(ctrl.signals()) >= {"vel_int", "rate_int", "v_sp", "a_sp", "torque_norm"}


def test_offboard_cascade_wrench_is_the_nominal_wrench_of_its_px4_outputs():
    """The rate loop's normalised torque and thrust are mixed in PX4's output space (u = u_max out); the command's
    wrench is what those motor speeds give, and normalising it returns the same controls."""
    ctrl, mixer = Px4Cascade(OS4), Mixer(OS4)
    est = hover_estimate()
    est.omega_flu = np.array([[-0.2, 0.1, 0.0]])
    ctrl.reset(1, 0.0, est, hover_reference())
    cmd = ctrl.update(0.002, est, hover_reference())
    sig = ctrl.signals()
    controls = np.concatenate([sig["torque_norm"], np.linalg.norm(sig["thrust_vec_norm"], axis=1)[:, None]], axis=1)
    u, _ = mixer.motor_speeds_from_normalised(controls)
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s, u, rtol=1e-12)
    thrust, torque = mixer.denormalise(controls)
    np.testing.assert_allclose(cmd.thrust_n, thrust, rtol=1e-12)
    np.testing.assert_allclose(cmd.torque_flu_nm, torque, rtol=1e-12)
    np.testing.assert_allclose(mixer.normalise(cmd.thrust_n, cmd.torque_flu_nm), controls, rtol=1e-9, atol=1e-12)
    assert cmd.torque_flu_nm[0, 0] > 0.0 and cmd.torque_flu_nm[0, 1] < 0.0


def test_gain_file_defaults_overrides_and_errors(tmp_path):
    assert Px4CascadeGains.load("px4") == Px4CascadeGains()
    ctrl = make_px4_cascade(OS4, rate__mc_rollrate_p=0.1)
    assert ctrl.gains.rate.mc_rollrate_p == 0.1
    bad = tmp_path / "bad.toml"
    bad.write_text("[rate]\nmc_rollrate_q = 1.0\n")
    with pytest.raises(GainsError, match=r"bad.toml: rate.mc_rollrate_q: unknown key"):
        Px4CascadeGains.load(bad)
    bad.write_text("[attitude]\nmc_yaw_weight = 2.0\n")
    with pytest.raises(GainsError, match=r"bad.toml: AttitudeGains: mc_yaw_weight: must be in \[0, 1\]"):
        Px4CascadeGains.load(bad)
