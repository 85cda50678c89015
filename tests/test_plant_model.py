"""Physics checks of sitl_plant.model: equilibria, signs, conservation laws, ground, convergence, batching."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl_plant import disturbances as dist
from sitl_plant.model import (IDX_P, IDX_Q, IDX_U, IDX_V, IDX_W, STATE_DIM, Plant, hover_state, params_array,
                              resting_state)
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.rotations import euler_from_quat, quat_from_euler, quat_to_rotmat
from sitl_plant.uncertainty import sample_uncertainty

OS4 = load_vehicle("os4")
LUUKKONEN = load_vehicle("luukkonen")


def no_drag(p):
    return dataclasses.replace(p, drag_n_per_m_s=(0.0, 0.0, 0.0), rot_friction_nm_per_rad2_s2=(0.0, 0.0, 0.0))


def rotors_only(p):
    """No drag, no thrust, no yaw drag: only rigid body + rotor gyroscopic and reaction torques remain."""
    return dataclasses.replace(no_drag(p), thrust_coeff_n_s2_per_rad2=0.0, yaw_drag_coeff_nm_s2_per_rad2=0.0)


def state(p, position=(0.0, 0.0, 5.0), rpy=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0), u=None):
    x = resting_state(1, position)
    x[0, IDX_Q] = quat_from_euler(*rpy)
    x[0, IDX_V], x[0, IDX_W] = v, w
    x[0, IDX_U] = p.hover_motor_speed_rad_s if u is None else u
    return x


def rotor_momentum_flu(p, u):
    """Rotors' angular momentum in the body frame: rotor i spins at s_i u_i e3, s = (-1, +1, -1, +1)."""
    return np.array([0.0, 0.0, p.rotor_inertia_kg_m2 * (-u[0] + u[1] - u[2] + u[3])])


def world_angular_momentum(p, x):
    inertia = np.diag(p.inertia_kg_m2)
    body = inertia @ x[IDX_W] + rotor_momentum_flu(p, x[IDX_U])
    return quat_to_rotmat(x[IDX_Q]) @ body


# --- equilibria and gravity ----------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [OS4, LUUKKONEN], ids=lambda p: p.name)
def test_hover_holds_position_within_1mm_for_10s(params):
    plant = Plant(params, x0=hover_state(params, position_enu=(1.0, -2.0, 3.0), yaw=0.4))
    p0 = plant.x[0, IDX_P].copy()
    u = np.full(4, params.hover_motor_speed_rad_s)
    for _ in range(10_000):
        plant.step(u)
    assert plant.t == pytest.approx(10.0)
    assert np.linalg.norm(plant.x[0, IDX_P] - p0) < 1e-3
    assert np.abs(plant.derivatives()[0, IDX_V]).max() < 1e-9


def test_free_fall_with_motors_off_accelerates_at_g():
    params = no_drag(OS4)
    plant = Plant(params, x0=state(params, position=(0.0, 0.0, 100.0), u=0.0))
    g = params.gravity_m_s2
    np.testing.assert_allclose(plant.derivatives()[0, IDX_V], [0.0, 0.0, -g], atol=1e-12)
    np.testing.assert_allclose(plant.specific_force_flu()[0], 0.0, atol=1e-12)
    plant.step(np.zeros(4), 2000)
    t = plant.t
    np.testing.assert_allclose(plant.x[0, IDX_P], [0.0, 0.0, 100.0 - 0.5 * g * t * t], atol=1e-9)
    np.testing.assert_allclose(plant.x[0, IDX_V], [0.0, 0.0, -g * t], atol=1e-9)
    assert not plant.on_ground()[0]


def test_free_fall_with_drag_is_slower_than_g():
    plant = Plant(OS4, x0=state(OS4, position=(0.0, 0.0, 100.0), u=0.0))
    plant.step(np.zeros(4), 1000)
    vz = plant.x[0, 5]
    assert -OS4.gravity_m_s2 < vz < -OS4.gravity_m_s2 * (1 - 1e-3)


# --- ground --------------------------------------------------------------------------------------------------
def test_ground_holds_a_disarmed_vehicle_at_rest():
    x0 = resting_state(1, (1.0, 2.0, 0.0), yaw=0.7)
    plant = Plant(OS4, x0=x0)
    assert plant.on_ground()[0]
    plant.step(np.zeros(4), 5000)
    np.testing.assert_array_equal(plant.x, x0)
    assert plant.on_ground()[0]
    np.testing.assert_allclose(plant.specific_force_flu()[0], [0.0, 0.0, OS4.gravity_m_s2], atol=1e-12)
    np.testing.assert_array_equal(plant.derivatives()[0, :13], 0.0)


def test_ground_holds_below_weight_without_drift_or_spin():
    """90 % of the weight, a yaw-torque command and a sideways push: the vehicle must not move at all."""
    x0 = resting_state(1, (0.0, 0.0, 0.0), yaw=-1.2)
    push = dist.step((0.3, -0.2, 0.0), 0.0) + dist.step((0.001, 0.002, 0.003), 0.0, target="d2")
    plant = Plant(OS4, x0=x0, disturbance=push)
    u_h = OS4.hover_motor_speed_rad_s * math.sqrt(0.9)
    plant.step(np.array([1.05, 0.95, 1.05, 0.95]) * u_h, 3000)
    np.testing.assert_array_equal(plant.x[0, :13], x0[0, :13])
    assert plant.on_ground()[0]


def test_vehicle_lifts_off_when_thrust_exceeds_weight():
    plant = Plant(OS4)
    plant.step(np.full(4, OS4.hover_motor_speed_rad_s * 1.1), 1000)
    assert plant.x[0, 2] > 0.05 and plant.x[0, 5] > 0
    assert not plant.on_ground()[0]


def test_a_falling_vehicle_is_caught_level_keeping_yaw():
    x0 = state(OS4, position=(0.5, 0.0, 1.0), rpy=(0.3, -0.2, 0.9), v=(1.0, 0.0, -1.0), u=0.0)
    plant = Plant(OS4, x0=x0)
    plant.step(np.zeros(4), 1000)
    x = plant.x[0]
    assert plant.on_ground()[0] and x[2] == 0.0
    np.testing.assert_array_equal(x[IDX_V], 0.0)
    np.testing.assert_array_equal(x[IDX_W], 0.0)
    roll, pitch, yaw = euler_from_quat(x[IDX_Q])
    assert roll == 0.0 and pitch == 0.0
    assert yaw == pytest.approx(0.9, abs=1e-9)
    caught_at = x[IDX_P].copy()
    plant.step(np.zeros(4), 500)
    np.testing.assert_array_equal(plant.x[0, IDX_P], caught_at)


def test_ground_off_lets_the_vehicle_fall_through():
    plant = Plant(OS4, ground=False)
    plant.step(np.zeros(4), 100)
    assert plant.x[0, 2] < 0 and not plant.on_ground()[0]


# --- motors --------------------------------------------------------------------------------------------------
def test_motor_lag_reaches_63_percent_after_one_time_constant():
    plant = Plant(OS4, x0=state(OS4, u=100.0))
    step_to = 300.0
    target = 100.0 + (1.0 - math.exp(-1.0)) * (step_to - 100.0)
    k = 0
    while plant.x[0, 13] < target:
        plant.step(np.full(4, step_to))
        k += 1
    assert abs(k - OS4.motor_time_constant_s / plant.dt) <= 1.0


def test_motor_command_is_clipped_to_the_speed_limits():
    plant = Plant(OS4, x0=state(OS4, u=200.0))
    plant.step(np.array([1000.0, -50.0, 200.0, 200.0]), 2000)
    u_max = OS4.motor_speed_max_rad_s
    np.testing.assert_array_equal(plant.u_cmd_rad_s[0], [u_max, 0.0, 200.0, 200.0])
    assert plant.x[0, 13] == pytest.approx(u_max, rel=1e-6)
    assert plant.x[0, 14] == pytest.approx(0.0, abs=1e-6)


def test_motor_effectiveness_cuts_thrust_from_the_fault_time():
    """0.7 on rotor 4 (+y) from t = 0.5 s: full hover before, then less thrust and a negative roll torque."""
    params = OS4
    u = np.full(4, params.hover_motor_speed_rad_s)
    plant = Plant(params, x0=hover_state(params), motor_effectiveness=[1.0, 1.0, 1.0, 0.7], motor_fault_t0_s=0.5)
    plant.step(u, 499)
    assert plant.wrench()["thrust_n"][0] == pytest.approx(params.weight_n, rel=1e-12)
    np.testing.assert_allclose(plant.x[0, IDX_W], 0.0, atol=1e-15)
    plant.step(u, 1)
    w = plant.wrench()
    k_u2 = params.thrust_coeff_n_s2_per_rad2 * u[0] ** 2
    assert w["thrust_n"][0] == pytest.approx(3.7 * k_u2, rel=1e-12)
    assert w["torque_flu_nm"][0, 0] == pytest.approx(-0.3 * params.arm_length_m * k_u2, rel=1e-12)
    plant.step(u, 200)
    assert plant.x[0, 10] < 0 and plant.x[0, 5] < 0


# --- torque signs --------------------------------------------------------------------------------------------
def test_raising_motor_4_rolls_positive_and_motor_1_pitches_positive():
    params = OS4
    u_h = params.hover_motor_speed_rad_s
    for motor, axis in ((3, 0), (0, 1)):      # rotor 4 at +y -> +roll; rotor 1 at -x -> +pitch (nose down)
        u = np.full(4, u_h)
        u[motor] *= 1.05
        plant = Plant(params, x0=state(params, u=u))
        torque = plant.wrench()["torque_flu_nm"][0]
        extra = u[motor] ** 2 - u_h ** 2
        expected = params.arm_length_m * params.thrust_coeff_n_s2_per_rad2 * extra
        yaw = params.yaw_drag_coeff_nm_s2_per_rad2 * extra * (1 if motor == 0 else -1)  # 1 is CW, 4 is CCW
        np.testing.assert_allclose(torque, np.insert([0.0, yaw], axis, expected), rtol=1e-12, atol=1e-15)
        omega_dot = plant.derivatives()[0, IDX_W]
        assert omega_dot[axis] == pytest.approx(expected / params.inertia_kg_m2[axis], rel=1e-12)
        plant.step(u, 100)
        assert euler_from_quat(plant.x[0, IDX_Q])[axis] > 0


def test_yaw_torque_and_reaction_torque_signs():
    """Rotors 1, 3 spin clockwise seen from above: their drag torque, and speeding them up, yaw the body CCW (+z)."""
    params = OS4
    u_h = params.hover_motor_speed_rad_s
    u = np.array([1.05, 1.0, 1.05, 1.0]) * u_h
    steady = Plant(params, x0=state(params, u=u))
    expected = params.yaw_drag_coeff_nm_s2_per_rad2 * 2.0 * (u[0] ** 2 - u_h ** 2)
    assert steady.wrench()["torque_flu_nm"][0, 2] == pytest.approx(expected, rel=1e-12)
    assert steady.derivatives()[0, 12] == pytest.approx(expected / params.inertia_kg_m2[2], rel=1e-12)

    spinning_up = Plant(params, x0=state(params))
    spinning_up.step(u, 1)                   # command above the state: rotors 1, 3 accelerate
    react = spinning_up.wrench()["reaction_flu_nm"][0]
    u_dot = spinning_up.derivatives()[0, IDX_U]
    assert react[2] > 0
    assert react[2] == pytest.approx(params.rotor_inertia_kg_m2 * (u_dot[0] - u_dot[1] + u_dot[2] - u_dot[3]))


def test_gyroscopic_precession_sign():
    """Rotors 2, 4 (CCW) faster: net rotor momentum h along +z; a roll rate p > 0 then pitches up: -Omega x h > 0."""
    params = OS4
    u = np.array([200.0, 250.0, 200.0, 250.0])
    plant = Plant(params, x0=state(params, u=u, w=(0.5, 0.0, 0.0)))
    h = rotor_momentum_flu(params, u)
    assert h[2] > 0
    gyro = plant.wrench()["gyro_flu_nm"][0]
    np.testing.assert_allclose(gyro, -np.cross([0.5, 0.0, 0.0], h), rtol=1e-12)
    assert gyro[1] > 0
    assert plant.derivatives()[0, 11] == pytest.approx(gyro[1] / params.inertia_kg_m2[1], rel=1e-12)


# --- conservation laws ---------------------------------------------------------------------------------------
def test_torque_free_spin_conserves_angular_momentum_and_energy():
    params = dataclasses.replace(no_drag(OS4), inertia_kg_m2=(7.5e-3, 9.5e-3, 1.3e-2))  # tumbling, 3 distinct axes
    x0 = state(params, rpy=(0.3, -0.4, 1.0), w=(1.0, -2.0, 3.0), u=0.0)
    plant = Plant(params, x0=x0, ground=False)
    inertia = np.diag(params.inertia_kg_m2)
    l0 = world_angular_momentum(params, plant.x[0])
    e0 = 0.5 * x0[0, IDX_W] @ inertia @ x0[0, IDX_W]
    for _ in range(20):
        plant.step(np.zeros(4), 100)
        w = plant.x[0, IDX_W]
        np.testing.assert_allclose(world_angular_momentum(params, plant.x[0]), l0, atol=1e-9 * np.linalg.norm(l0))
        assert 0.5 * w @ inertia @ w == pytest.approx(e0, rel=1e-9)
    assert np.abs(plant.x[0, IDX_W] - x0[0, IDX_W]).max() > 0.1   # it really tumbled


def test_spinning_rotors_conserve_total_angular_momentum():
    """Body + rotors, rotors at unequal constant speeds: checks the sign of tau_g = I_r Omega x e3 (u1-u2+u3-u4)."""
    params = rotors_only(OS4)
    x0 = state(params, rpy=(0.2, 0.1, -0.5), w=(2.0, -1.0, 0.5), u=[100.0, 300.0, 150.0, 250.0])
    plant = Plant(params, x0=x0, ground=False)
    l0 = world_angular_momentum(params, plant.x[0])
    plant.step(x0[0, IDX_U], 2000)
    np.testing.assert_allclose(world_angular_momentum(params, plant.x[0]), l0, atol=1e-9 * np.linalg.norm(l0))
    assert np.abs(plant.x[0, IDX_W] - x0[0, IDX_W]).max() > 0.01   # the gyroscopic term acted


def test_rotor_spin_up_yaws_the_body_by_reaction():
    """From rest, spin CW rotors 1 and 3 up: total momentum stays zero, so I_z r = -h_z = +I_r (u1 + u3)."""
    params = rotors_only(OS4)
    plant = Plant(params, x0=state(params, u=0.0), ground=False)
    plant.step(np.array([200.0, 0.0, 200.0, 0.0]), 300)
    u = plant.x[0, IDX_U]
    assert plant.x[0, 12] > 0
    np.testing.assert_allclose(world_angular_momentum(params, plant.x[0]), 0.0, atol=1e-12)
    assert plant.x[0, 12] == pytest.approx(params.rotor_inertia_kg_m2 * (u[0] + u[2]) / params.inertia_kg_m2[2],
                                           rel=1e-9)


# --- derivatives, accelerometer ------------------------------------------------------------------------------
def test_derivatives_match_the_integrated_motion():
    x0 = state(OS4, rpy=(0.2, -0.1, 0.3), v=(1.0, -0.5, 0.3), w=(0.4, -0.3, 0.8), u=[200.0, 230.0, 210.0, 240.0])
    disturbance = dist.step((0.1, 0.2, -0.3), 0.0) + dist.step((0.002, -0.001, 0.003), 0.0, target="d2")
    h = 1e-8     # the motor-driven torque changes at ~1e3 rad/s^3 here: (h / 2) x_ddot must stay small
    plant = Plant(OS4, x0=x0, dt=h, disturbance=disturbance)
    u_cmd = np.array([260.0, 200.0, 220.0, 230.0])
    plant.step(u_cmd, 1)
    plant.set_state(x0, 0.0)
    plant._uc[:] = u_cmd        # the command held at x0, as after a step
    xdot = plant.derivatives()[0]
    plant.step(u_cmd, 1)
    fd = (plant.x[0] - x0[0]) / h
    np.testing.assert_allclose(fd, xdot, rtol=1e-5, atol=1e-6)


def test_specific_force_in_hover_and_tilted_flight():
    hover = Plant(OS4, x0=hover_state(OS4, yaw=1.0))
    np.testing.assert_allclose(hover.specific_force_flu()[0], [0.0, 0.0, OS4.gravity_m_s2], atol=1e-12)
    x0 = state(OS4, rpy=(0.3, 0.2, -0.4), v=(2.0, 1.0, -1.0))
    plant = Plant(OS4, x0=x0)
    a = plant.derivatives()[0, IDX_V]
    r = quat_to_rotmat(plant.x[0, IDX_Q])
    np.testing.assert_allclose(plant.specific_force_flu()[0], r.T @ (a + [0.0, 0.0, OS4.gravity_m_s2]), atol=1e-12)
    thrust = plant.wrench()["thrust_n"][0]
    drag_flu = r.T @ (-np.array(OS4.drag_n_per_m_s) * x0[0, IDX_V])
    np.testing.assert_allclose(plant.specific_force_flu()[0], (np.array([0, 0, thrust]) + drag_flu) / OS4.mass_kg,
                               atol=1e-12)


# --- integration ---------------------------------------------------------------------------------------------
def _manoeuvre(dt: float) -> np.ndarray:
    params = OS4
    x0 = state(params, rpy=(0.1, -0.2, 0.3), v=(1.0, 0.5, -0.2), w=(0.3, -0.2, 0.5))
    disturbance = (dist.sinusoid((0.3, 0.2, 0.1), 2.0, (0.0, 1.0, 2.0), -1.0)
                   + dist.sinusoid((0.002, 0.001, 0.001), 3.0, (0.5, 0.0, 1.0), -1.0, target="d2"))
    plant = Plant(params, x0=x0, dt=dt, disturbance=disturbance, ground=False)
    plant.step(np.array([1.04, 0.97, 1.0, 1.02]) * params.hover_motor_speed_rad_s, round(1.0 / dt))
    return plant.x[0].copy()


def test_rk4_converges_at_fourth_order():
    """Halving dt divides the error by ~16 (dt from tau_m / 2 down; larger dt is not yet asymptotic)."""
    reference = _manoeuvre(3.125e-4)
    errors = [np.linalg.norm(_manoeuvre(dt) - reference) for dt in (0.01, 0.005, 0.0025)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(13.0 < r < 19.0 for r in ratios), (errors, ratios)


# --- batch ---------------------------------------------------------------------------------------------------
def _batch_setup(n: int):
    params, _ = sample_uncertainty(OS4, 0.15, n, seed=3)
    rng = np.random.default_rng(5)
    x0 = np.concatenate([hover_state(p, position_enu=(0.0, 0.0, 2.0)) for p in params])
    x0[:, IDX_W] = rng.normal(0.0, 0.3, (n, 3))
    x0[-1] = resting_state(1, (1.0, 1.0, 0.0))[0]                      # one vehicle on the ground
    disturbances = [dist.gusts((0.2, 0.2, 0.1), 0.5, seed=i) + dist.step((0.0, 0.0, 0.002), 0.3 * i, target="d2")
                    for i in range(n - 1)] + [dist.paper_sinusoid(0.5, 0.2)]
    commands = rng.uniform(150.0, 330.0, (50, n, 4))
    return params, x0, disturbances, commands


def test_batch_equals_single_runs_bitwise():
    n = 5
    params, x0, disturbances, commands = _batch_setup(n)
    effectiveness = np.linspace(0.6, 1.0, 4 * n).reshape(n, 4)
    batch = Plant(params, x0=x0, disturbance=disturbances, motor_effectiveness=effectiveness, motor_fault_t0_s=0.1)
    for u in commands:
        batch.step(u, 4)
    for i in range(n):
        single = Plant(params[i], x0=x0[i], disturbance=disturbances[i],
                       motor_effectiveness=effectiveness[i], motor_fault_t0_s=0.1)
        for u in commands:
            single.step(u[i], 4)
        np.testing.assert_array_equal(batch.x[i], single.x[0])
        np.testing.assert_array_equal(batch.derivatives()[i], single.derivatives()[0])


def test_identical_vehicles_in_a_batch_match_one_vehicle():
    x0 = state(OS4, w=(0.2, -0.1, 0.3))
    batch = Plant(OS4, n=7, x0=x0[0], disturbance=dist.gusts((0.3, 0.3, 0.3), 0.4, seed=9))
    single = Plant(OS4, x0=x0, disturbance=dist.gusts((0.3, 0.3, 0.3), 0.4, seed=9))
    u = np.array([230.0, 220.0, 228.0, 225.0])
    batch.step(u, 500)
    single.step(u, 500)
    assert np.array_equal(batch.x, np.repeat(single.x, 7, axis=0))


# --- API shapes and errors -----------------------------------------------------------------------------------
def test_api_shapes_and_packed_params():
    plant = Plant(OS4, n=3)
    assert plant.x.shape == (3, STATE_DIM) and plant.n == 3 and plant.dt == 1e-3 and plant.t == 0.0
    plant.step(np.zeros((3, 4)), 2)
    assert plant.t == pytest.approx(2e-3)
    plant.set_state(hover_state(OS4, 3), t=5.0)
    assert plant.t == 5.0
    w = plant.wrench()
    assert w["thrust_n"].shape == (3,) and w["torque_flu_nm"].shape == (3, 3)
    assert plant.on_ground().shape == (3,) and plant.specific_force_flu().shape == (3, 3)
    a = params_array(OS4)
    assert a[0] == OS4.mass_kg and a.dtype == np.float64


@pytest.mark.parametrize("call", [
    lambda p: p.step(np.zeros(3)),
    lambda p: p.step(np.zeros((3, 4))),
    lambda p: p.step(np.zeros(4), 0),
    lambda p: p.set_state(np.zeros((2, STATE_DIM))),
    lambda p: p.set_state(np.zeros(STATE_DIM)),         # zero quaternion
])
def test_bad_arguments_raise_value_error(call):
    with pytest.raises(ValueError):
        call(Plant(OS4, n=2))
