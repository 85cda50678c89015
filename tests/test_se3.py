"""Geometric SE(3) controller (Lee, Leok, McClamroch 2010) in ENU/FLU."""
import math
from pathlib import Path

import numpy as np
import pytest

from offboard.controllers.base import Estimate, Reference
from offboard.controllers.gains import GainsError
from offboard.controllers.se3 import Se3, Se3Gains, desired_attitude
from offboard.trajectories.analytic import Helix
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.rotations import quat_from_euler, quat_from_rotmat, quat_to_rotmat

OS4 = load_vehicle("os4")
HELIX = Helix(centre_enu=(0.0, 0.0, 2.0))


def flat_state(ref: Reference, params=OS4):
    """The estimate of a vehicle exactly on the reference: R_d, Omega_d of the flat outputs, exact acceleration."""
    m, g = params.mass_kg, params.gravity_m_s2
    force = m * (ref.a_enu + [0.0, 0.0, g])
    rd, wd, wd_dot = desired_attitude(force, m * ref.jerk_enu, m * ref.snap_enu, ref.yaw, ref.yaw_rate, ref.yaw_acc)
    est = Estimate(ref.p_enu[None].copy(), ref.v_enu[None].copy(), ref.a_enu[None].copy(),
                   quat_from_rotmat(rd)[None], wd[None].copy(), wd_dot[None].copy())
    return est, rd, wd, wd_dot


def hover_reference():
    zero = np.zeros(3)
    return Reference(np.array([0.0, 0.0, 1.0]), zero, zero, zero, zero, 0.0, 0.0, 0.0)


def level_estimate(p=(0.0, 0.0, 1.0), q=(1.0, 0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    zero = np.zeros((1, 3))
    return Estimate(np.array([p], float), zero, zero, np.array([q], float), np.array([omega], float), zero)


def test_flat_rates_match_finite_differences_of_the_desired_attitude():
    m, g, h, t = OS4.mass_kg, OS4.gravity_m_s2, 1e-5, 1.3

    def attitude(tt):
        r = HELIX.sample(tt)
        force = m * (r.a_enu + [0.0, 0.0, g])
        return desired_attitude(force, m * r.jerk_enu, m * r.snap_enu, r.yaw, r.yaw_rate, r.yaw_acc)

    rd, wd, wd_dot = attitude(t)
    w_hat = rd.T @ (attitude(t + h)[0] - attitude(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(wd, [w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]], atol=1e-8)
    np.testing.assert_allclose(wd_dot, (attitude(t + h)[1] - attitude(t - h)[1]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(rd.T @ rd, np.eye(3), atol=1e-12)
    assert np.dot(rd[:, 0], [math.cos(HELIX.sample(t).yaw), math.sin(HELIX.sample(t).yaw), 0.0]) > 0.9


def test_on_the_trajectory_the_command_is_pure_feed_forward():
    ctrl = Se3(OS4)
    ref = HELIX.sample(2.0)
    est, rd, wd, wd_dot = flat_state(ref)
    ctrl.reset(1, 2.0, est, ref)
    cmd = ctrl.update(2.0, est, ref)
    s = ctrl.signals()
    np.testing.assert_allclose(s["e_R"], 0.0, atol=1e-12)
    np.testing.assert_allclose(s["e_Omega"], 0.0, atol=1e-12)
    j = np.array(OS4.inertia_kg_m2)
    expected = np.cross(wd, j * wd) + j * wd_dot      # Omega x J Omega + J Omega_dot_d at R = R_d
    np.testing.assert_allclose(cmd.torque_flu_nm[0], expected, atol=1e-12)
    m_a = OS4.mass_kg * np.linalg.norm(ref.a_enu + [0, 0, OS4.gravity_m_s2])
    assert cmd.thrust_n[0] == pytest.approx(m_a, rel=1e-12)
    np.testing.assert_allclose(cmd.rates_sp_flu[0], wd, atol=1e-12)


def test_hover_at_the_reference_commands_the_hover_speed():
    ctrl = Se3(OS4)
    ctrl.reset(1, 0.0, level_estimate(), hover_reference())
    cmd = ctrl.update(0.0, level_estimate(), hover_reference())
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s, OS4.hover_motor_speed_rad_s, rtol=1e-12)
    assert not cmd.saturated[0]


def test_position_error_pushes_back_and_tilts_toward_the_reference():
    ctrl = Se3(OS4)
    cmd = ctrl.update(0.0, level_estimate(p=(0.5, 0.0, 1.0)), hover_reference())   # 0.5 m east of the target
    s = ctrl.signals()
    assert s["F_des"][0, 0] == pytest.approx(-16.0 * OS4.mass_kg * 0.5)
    assert s["e_R"][0, 1] > 0.0                          # desired pitch is negative: the nose goes up to fly west
    assert cmd.torque_flu_nm[0, 1] < 0.0


def test_attitude_error_is_restored():
    ctrl = Se3(OS4)
    cmd = ctrl.update(0.0, level_estimate(q=quat_from_euler(0.1, 0.0, 0.0)), hover_reference())
    assert cmd.torque_flu_nm[0, 0] < 0.0
    assert ctrl.signals()["e_R"][0, 0] == pytest.approx(math.sin(0.1), rel=1e-3)
    cmd = ctrl.update(0.0, level_estimate(q=quat_from_euler(0.0, 0.0, -0.3)), hover_reference())
    assert cmd.torque_flu_nm[0, 2] > 0.0


def test_rates_setpoint_cancels_the_feedback_when_followed():
    ctrl = Se3(OS4)
    est = level_estimate(q=quat_from_euler(0.1, -0.05, 0.2))
    rates_sp = ctrl.update(0.0, est, hover_reference()).rates_sp_flu
    est.omega_flu = rates_sp.copy()
    cmd = ctrl.update(0.0, est, hover_reference())
    j, w = np.array(OS4.inertia_kg_m2), rates_sp[0]
    np.testing.assert_allclose(cmd.torque_flu_nm[0], np.cross(w, j * w), atol=1e-12)   # feedback part is zero


def test_gains_scale_with_the_nominal_vehicle_and_load(tmp_path):
    ctrl = Se3(OS4, Se3Gains.load("se3"))
    # k_R roll = 107.4 x 7.5e-3 = 0.81 (control-law.md: ~0.80): a unit roll error gives -k_R sin(err) torque.
    cmd = ctrl.update(0.0, level_estimate(q=quat_from_euler(0.01, 0.0, 0.0)), hover_reference())
    assert cmd.torque_flu_nm[0, 0] == pytest.approx(-0.8055 * math.sin(0.01), rel=1e-4)
    cmd = ctrl.update(0.0, level_estimate(p=(0.0, 0.0, 0.9)), hover_reference())
    assert cmd.thrust_n[0] == pytest.approx(OS4.weight_n + 16.0 * 0.65 * 0.1)
    bad = tmp_path / "g.toml"
    bad.write_text("[se3]\nkx_per_kg = 0\n")
    with pytest.raises(GainsError, match=r"g.toml: se3.kx_per_kg: must be > 0"):
        Se3Gains.load(bad)
    bad.write_text("[se4]\n")
    with pytest.raises(GainsError, match=r"g.toml: se4: unknown table"):
        Se3Gains.load(bad)


def test_batch_of_vehicles_shares_one_kernel():
    ctrl = Se3(OS4, n=2)
    zero = np.zeros((2, 3))
    est = Estimate(np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]), zero, zero,
                   np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)), zero, zero)
    cmd = ctrl.update(0.0, est, hover_reference())
    assert cmd.motor_speed_cmd_rad_s.shape == (2, 4)
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s[0], OS4.hover_motor_speed_rad_s)
    assert not np.allclose(cmd.motor_speed_cmd_rad_s[1], OS4.hover_motor_speed_rad_s)
    u, sat = Mixer(OS4).motor_speeds(cmd.thrust_n, cmd.torque_flu_nm)
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s, u, rtol=1e-12)
    # every vehicle's attitude setpoint, not only the last one's (a kernel once wrote q_sp after the loop)
    np.testing.assert_allclose(cmd.q_sp_enu_flu[0], [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert np.all(np.abs(np.linalg.norm(cmd.q_sp_enu_flu, axis=1) - 1.0) < 1e-12)
    assert not np.allclose(cmd.q_sp_enu_flu[1], cmd.q_sp_enu_flu[0])


def test_quat_from_rotmat_round_trips_every_branch():
    rng = np.random.default_rng(3)
    quats = list(rng.standard_normal((500, 4))) + [np.array(v, float) for v in
                                                    ([0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0.1, 0.9, 0.4, 0])]
    for q in quats:
        q = q / np.linalg.norm(q) * (1.0 if q[0] >= 0 else -1.0)
        np.testing.assert_allclose(quat_from_rotmat(quat_to_rotmat(q)), q, atol=1e-12)


# --- Se3I: geometric SE(3) with integral action ------------------------------------------------------------------
def _fly(name, true_params, duration_s=10.0, trajectory="hover", **overrides):
    from offboard.controllers.registry import make_controller
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    ctrl = make_controller(name, OS4, **overrides)
    res = simulate(ctrl, from_spec(trajectory), true_params=true_params, duration_s=duration_s,
                   windows=((duration_s - 2.0, duration_s),), signals_every=0)
    return ctrl, res


def test_se3i_without_integral_gains_is_se3_to_the_bit():
    _, a = _fly("se3", OS4, 3.0, "helix")
    _, b = _fly("se3i", OS4, 3.0, "helix", ki_per_kg=0.0, kI_per_inertia=0.0)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.rates_sp, b.rates_sp)


def test_se3i_removes_the_steady_error_of_a_heavier_vehicle():
    heavy = OS4.scaled(mass=0.1)
    _, se3 = _fly("se3", heavy)
    ctrl, se3i = _fly("se3i", heavy)
    # se3: the missing 10 % of the weight over k_x: 0.1 g / 16 = 6.1 cm low
    assert se3.metrics["8-10 s"]["pos_rms_m"][0] == pytest.approx(0.1 * OS4.gravity_m_s2 / 16.0, rel=0.1)
    assert se3i.metrics["8-10 s"]["pos_rms_m"][0] < 1e-3
    # the integrator supplies the missing weight: k_i e_i,z = 0.1 g (in m/s^2 per nominal kg)
    assert ctrl.gains.ki_per_kg * ctrl.integral[0, 2] == pytest.approx(-0.1 * OS4.gravity_m_s2, rel=0.01)


def test_se3i_integrators_are_clamped_and_held_on_the_ground():
    from offboard.controllers.registry import make_controller
    ctrl = make_controller("se3i", OS4)
    far = level_estimate(p=(0.0, 0.0, -9.0))               # 10 m below the reference for 100 s
    ctrl.reset(1, 0.0, far, hover_reference())
    for k in range(1, 101):
        ctrl.update(float(k), far, hover_reference())
    assert ctrl.gains.ki_per_kg * abs(ctrl.integral[0, 2]) == pytest.approx(ctrl.gains.integral_acc_max_m_s2)
    ctrl.reset(1, 0.0, far, hover_reference())
    ctrl.set_ground_hold(np.array([True]))
    ctrl.update(1.0, far, hover_reference())
    assert np.all(ctrl.integral == 0.0)


def test_se3i_gain_file_refuses_integral_gains_outside_the_routh_bound(tmp_path):
    from offboard.controllers.se3 import Se3IGains
    text = (Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains" / "se3i.toml").read_text()
    path = tmp_path / "g.toml"
    path.write_text(text.replace("ki_per_kg = 16.0", "ki_per_kg = 100.0"))
    with pytest.raises(GainsError, match=r"se3\.ki_per_kg: must be < kx_per_kg kv_per_kg = 89.6 \(Routh\)") as exc:
        Se3IGains.load(path)
    assert "\n" not in str(exc.value) and str(exc.value).startswith(f"{path}: ")
