"""The adaptive MRISE controller kernel: round trips, fixed points, variants, anti-windup, batch = single."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from offboard.controllers.amrise import AdaptiveMrise, Mrise, thrust_attitude
from offboard.controllers.base import Estimate, Reference
from offboard.controllers.gains import load_gains
from offboard.controllers.registry import make_controller
from offboard.sim.simulate import simulate
from offboard.trajectories.analytic import Helix
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.rotations import euler_zyx, quat_from_euler, quat_to_rotmat

NOMINAL = load_vehicle("os4")
G = NOMINAL.gravity_m_s2
TAN45 = math.tan(math.radians(45.0))


def _estimate(n=1, q=(1.0, 0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), p=(0.0, 0.0, 1.0), a=(0.0, 0.0, 0.0)):
    rows = lambda v: np.tile(np.asarray(v, dtype=float), (n, 1))   # noqa: E731
    return Estimate(p_enu=rows(p), v_enu=rows((0, 0, 0)), a_enu=rows(a), q_enu_flu=rows(q), omega_flu=rows(omega),
                    omega_dot_flu=rows((0, 0, 0)))


def _hover_ref(p=(0.0, 0.0, 1.0), yaw=0.0):
    z = np.zeros(3)
    return Reference(p_enu=np.array(p), v_enu=z, a_enu=z, jerk_enu=z, snap_enu=z, yaw=yaw, yaw_rate=0.0, yaw_acc=0.0)


@settings(max_examples=200, deadline=None)
@given(tilt=st.floats(0.0, 0.99 * math.radians(45)), heading=st.floats(-math.pi, math.pi),
       yaw=st.floats(-math.pi, math.pi), norm=st.floats(1.5, 30.0))
def test_fv_to_thrust_and_attitude_round_trip(tilt, heading, yaw, norm):
    f = norm * np.array([math.sin(tilt) * math.cos(heading), math.sin(tilt) * math.sin(heading), math.cos(tilt)])
    fx, fy, fz, fn, phi, theta, limited = thrust_attitude(*f, yaw, TAN45, 1.0)
    assert not limited and (fx, fy, fz) == tuple(f)
    thrust = NOMINAL.mass_kg * fn
    # R(phi_d, theta_d, psi_d) e3 T / m reproduces F_V (typo 11 corrected)
    back = quat_to_rotmat(quat_from_euler(phi, theta, yaw))[:, 2] * thrust / NOMINAL.mass_kg
    np.testing.assert_allclose(back, f, atol=1e-9 * norm)


def test_tilt_limit_and_thrust_floor():
    fx, fy, fz, fn, phi, theta, limited = thrust_attitude(30.0, 0.0, 9.81, 0.0, TAN45, 1.0)
    assert limited and math.degrees(math.atan2(math.hypot(fx, fy), fz)) == pytest.approx(45.0)
    assert theta == pytest.approx(math.radians(45.0)) and phi == pytest.approx(0.0)
    fx, fy, fz, *_, limited = thrust_attitude(0.0, 0.0, -5.0, 0.0, TAN45, 1.0)
    assert limited and fz == 1.0   # F_z > 0 always: never command an upside-down thrust


def test_hover_is_a_fixed_point_and_every_command_field_is_filled():
    c = make_controller("amrise", NOMINAL)
    est, ref = _estimate(q=quat_from_euler(0.0, 0.0, 0.3)), _hover_ref(yaw=0.3)
    for k in range(50):
        cmd = c.update(k * 2e-3, est, ref)
    sig = c.signals()
    np.testing.assert_allclose(sig["F_V"], [[0.0, 0.0, G]], atol=1e-12)
    np.testing.assert_allclose(sig["tau_Omega"], 0.0, atol=1e-12)
    assert cmd.thrust_n == pytest.approx([NOMINAL.weight_n])
    np.testing.assert_allclose(cmd.torque_flu_nm, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s, NOMINAL.hover_motor_speed_rad_s, rtol=1e-12)
    np.testing.assert_allclose(cmd.rates_sp_flu, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd.q_sp_enu_flu, [quat_from_euler(0.0, 0.0, 0.3)], atol=1e-12)
    assert cmd.saturated.tolist() == [False]
    assert {"xi1", "xi2", "eta1", "xi3", "xi4", "eta2", "F_V", "tau_Omega", "lambda_hat_1", "lambda_hat_2",
            "thrust", "phi_d", "theta_d", "phi_d_raw", "theta_d_raw", "omega_d", "omega_d_dot", "omega_d_ddot",
            "saturated"} <= set(sig)


def test_position_error_drives_fv_against_it_and_adapts_lambda():
    c = make_controller("amrise", NOMINAL)
    ref = _hover_ref()
    est = _estimate(p=(0.1, 0.0, 1.0))   # 10 cm east of the setpoint
    for k in range(10):
        c.update(k * 2e-3, est, ref)
    sig = c.signals()
    assert sig["eta1"][0, 0] == pytest.approx(5.0 * 2.5 * 0.1)   # eta1 = k1 k2 xi1 at rest
    assert sig["F_V"][0, 0] < 0.0                                 # pushes back west
    assert sig["lambda_hat_1"][0, 0] > 1.0 and sig["lambda_hat_1"][0, 1] == pytest.approx(1.0)
    frozen = make_controller("mrise", NOMINAL)
    for k in range(10):
        frozen.update(k * 2e-3, est, ref)
    assert isinstance(frozen, Mrise) and frozen.signals()["lambda_hat_1"][0, 0] == 1.0


def test_kinematics_variants_agree_level_and_differ_when_tilted_and_turning():
    ref = _hover_ref()
    torques = {}
    for variant in ("consistent", "paper"):
        for label, q, omega in (("level", (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                ("tilted", quat_from_euler(0.3, 0.2, 0.0), (0.2, -0.1, 0.8))):
            c = AdaptiveMrise(NOMINAL, load_gains("amrise").with_overrides(kinematics=variant))
            est = _estimate(q=q, omega=omega)
            c.update(0.0, est, ref)
            torques[variant, label] = c.update(2e-3, est, ref).torque_flu_nm[0]
    np.testing.assert_allclose(torques["consistent", "level"], torques["paper", "level"], atol=1e-12)
    assert np.max(np.abs(torques["consistent", "tilted"] - torques["paper", "tilted"])) > 1e-3


def test_back_calculation_stops_tau_omega_windup_while_saturated():
    """A 57 deg roll error at hover saturates the mixer. Without back-calculation (or the authority clamp)
    tau_Omega grows without bound; with it, tau_Omega settles where the law's rate balances the pull towards the realised ~100 rad/s^2."""
    ref, est = _hover_ref(), _estimate(q=quat_from_euler(1.0, 0.0, 0.0))
    roll = {}
    for rate in (0.0, 50.0):
        c = AdaptiveMrise(NOMINAL, load_gains("mrise").with_overrides(back_calc_rate_1_s=rate, authority_clamp=False))
        for k in range(201):
            cmd = c.update(k * 2e-3, est, ref)
            if k in (100, 200):
                roll[rate, k] = abs(c.signals()["tau_Omega"][0, 0])
        assert cmd.saturated[0]
    assert roll[0.0, 200] > 1.8 * roll[0.0, 100]
    assert roll[50.0, 200] == pytest.approx(roll[50.0, 100], rel=0.02)
    assert roll[50.0, 200] < 0.15 * roll[0.0, 200]


def test_on_the_rate_path_the_torque_takes_no_thrust_from_the_back_calculation():
    """A 57 deg roll error at hover: counting its torque, the nominal mixer lowers thrust and the back-calculation
    pulls F_V down; with set_torque_applied(False) (the vehicle's rate loop makes the torque) thrust is allocated
    alone, F_V keeps hover and the motor command carries no torque."""
    ref, est = _hover_ref(), _estimate(q=quat_from_euler(1.0, 0.0, 0.0))
    fv = {}
    for applied in (True, False):
        c = make_controller("mrise", NOMINAL)
        c.set_torque_applied(applied)
        for k in range(101):
            cmd = c.update(k * 2e-3, est, ref)
        fv[applied] = np.linalg.norm(c.signals()["F_V"][0])
        if not applied:
            assert not cmd.saturated[0]
            np.testing.assert_allclose(cmd.motor_speed_cmd_rad_s[0], cmd.motor_speed_cmd_rad_s[0, 0], rtol=1e-12)
    assert cmd.torque_flu_nm[0, 0] < -0.1                   # the law still asks for the torque (rates_sp too)
    assert fv[True] < 0.9 * G and fv[False] == pytest.approx(G, rel=0.02)


def test_ground_hold_resets_lateral_and_attitude_and_lets_thrust_build():
    """Held: lateral F_V and tau_Omega stay at zero and lambda-hat is frozen; F_V_z integrates upward when the
    reference is above (a vehicle weaker than nominal must build thrust) but never below its take-off value."""
    c = make_controller("amrise", NOMINAL)
    est = _estimate(n=3, p=(0.5, 0.0, 0.0), q=quat_from_euler(0.2, 0.0, 0.0))
    above, below = _hover_ref(p=(0.0, 0.0, 1.0)), _hover_ref(p=(0.0, 0.0, -1.0))
    c.update(0.0, est, above)
    c.set_ground_hold(np.array([True, True, False]))
    lam = c.signals()["lambda_hat_1"].copy()
    for k in range(1, 20):
        c.update(k * 2e-3, est, above)
    sig = c.signals()
    np.testing.assert_allclose(sig["F_V"][0, :2], 0.0)
    assert sig["F_V"][0, 2] > G + 0.5                                     # thrust builds towards the reference
    np.testing.assert_allclose(sig["tau_Omega"][0], 0.0)
    np.testing.assert_allclose(sig["lambda_hat_1"][:2], lam[:2])
    assert abs(sig["F_V"][2, 0]) > 0.1 and abs(sig["tau_Omega"][2, 0]) > 0.1   # airborne: the full law
    c.reset(1, 0.0, _estimate(p=(0.0, 0.0, 0.0)), below)
    c.set_ground_hold(np.array([True]))
    for k in range(1, 20):
        c.update(k * 2e-3, _estimate(p=(0.0, 0.0, 0.0)), below)
    np.testing.assert_allclose(c.signals()["F_V"][0], [0.0, 0.0, G])     # one-sided: not wound down


def test_time_going_backwards_is_an_error():
    c = make_controller("amrise", NOMINAL)
    c.update(1.0, _estimate(), _hover_ref())
    with pytest.raises(ValueError, match="time went backwards"):
        c.update(0.5, _estimate(), _hover_ref())


def test_same_controller_object_gives_identical_single_and_batch_runs():
    c = make_controller("amrise", NOMINAL)
    kw = dict(true_params=NOMINAL, duration_s=3.0, signals_every=1)
    single = simulate(c, Helix(), n=1, **kw)
    batch = simulate(c, Helix(), n=3, **kw)
    for i in range(3):
        np.testing.assert_array_equal(batch.x[:, i], single.x[:, 0])
        np.testing.assert_array_equal(batch.u_cmd_rad_s[:, i], single.u_cmd_rad_s[:, 0])
        for name in ("F_V", "tau_Omega", "lambda_hat_1", "lambda_hat_2", "eta2"):
            np.testing.assert_array_equal(batch.signals[name][:, i], single.signals[name][:, 0])


@pytest.mark.parametrize("heading", ["measured", "desired"])
def test_a_yaw_error_turns_the_thrust_axis_only_with_the_papers_desired_heading(heading):
    """The vehicle is yawed 90 deg from psi_d = 0 and 1 m west of its setpoint, so F_V points east. Solved at the
    measured yaw, the commanded attitude tilts the thrust axis east; solved at psi_d (the paper) it tilts it
    north, a quarter turn off. q_sp keeps psi_d as its yaw and F_V's direction as its thrust axis either way."""
    c = AdaptiveMrise(NOMINAL, load_gains("mrise").with_overrides(tilt_heading=heading))
    est = _estimate(q=quat_from_euler(0.0, 0.0, math.pi / 2), p=(-1.0, 0.0, 1.0))
    for k in range(50):
        cmd = c.update(k * 2e-3, est, _hover_ref())
    s = c.signals()
    fv = s["F_V"][0] / np.linalg.norm(s["F_V"][0])
    assert fv[0] > 0.05 and abs(fv[1]) < 1e-6                   # east, up
    psi = math.pi / 2
    axis = quat_to_rotmat(quat_from_euler(s["phi_d_raw"][0], s["theta_d_raw"][0], psi)) @ [0.0, 0.0, 1.0]
    if heading == "measured":
        assert np.allclose(axis, fv, atol=1e-9)
    else:
        assert axis[1] == pytest.approx(fv[0], abs=1e-9) and abs(axis[0]) < 1e-9   # east turned a quarter: north
    q_sp = cmd.q_sp_enu_flu[0]
    filtered = quat_to_rotmat(quat_from_euler(s["phi_d"][0], s["theta_d"][0], psi if heading == "measured" else 0.0))
    assert np.allclose(quat_to_rotmat(q_sp) @ [0.0, 0.0, 1.0], filtered @ [0.0, 0.0, 1.0], atol=1e-9)
    assert abs(euler_zyx(q_sp)[2]) < 1e-9


def test_the_authority_clamp_bounds_tau_omega_at_the_nominal_mixers_reach():
    """A held 1 rad yaw error: the yaw channel of tau_Omega integrates past what the mixer can realise
    (0.5 torque scale / I_z, about 9 rad/s^2 on os4) unless clamped; with the clamp it stops there."""
    from sitl_plant.vehicle.mixer import Mixer
    reach = 0.5 * Mixer([NOMINAL]).torque_scale_nm[0] / np.asarray(NOMINAL.inertia_kg_m2)
    est = _estimate(q=quat_from_euler(0.0, 0.0, 1.0))
    yaw = {}
    for clamp in (False, True):
        c = AdaptiveMrise(NOMINAL, load_gains("mrise").with_overrides(authority_clamp=clamp, back_calc_rate_1_s=0.0))
        for k in range(200):
            c.update(k * 2e-3, est, _hover_ref())
        yaw[clamp] = abs(c.signals()["tau_Omega"][0, 2])
    assert 5.0 < reach[2] < 15.0 and reach[0] > 5 * reach[2]
    assert yaw[False] > 2 * reach[2]
    assert yaw[True] == pytest.approx(reach[2], rel=1e-9)


def test_the_yaw_error_the_law_sees_is_bounded_by_yaw_error_max():
    """A 2 rad yaw error: xi3's yaw is the error itself without the bound (the paper), the bound with it; roll and
    pitch untouched."""
    est = _estimate(q=quat_from_euler(0.1, -0.05, 2.0))
    xi3 = {}
    for bound in (math.inf, 0.5):
        c = AdaptiveMrise(NOMINAL, load_gains("mrise").with_overrides(yaw_error_max_rad=bound))
        c.update(0.0, est, _hover_ref())
        xi3[bound] = c.signals()["xi3"][0]
    assert xi3[math.inf][2] == pytest.approx(2.0, abs=1e-9)
    assert xi3[0.5][2] == pytest.approx(0.5, abs=1e-12)
    assert xi3[0.5][:2] == pytest.approx(xi3[math.inf][:2], abs=1e-12)


def _saturated_pitched_step(consistent_mix: bool):
    """One step at 0.35 rad of pitch, far below the reference (thrust at the top) and with tau_Omega wound to a large
    yaw demand: -> (Euler acceleration the mixed motor speeds realise, tau_Omega the law asked for) [rad/s^2]."""
    from sitl_plant.vehicle.mixer import Mixer
    from sitl_plant.vehicle.rotations import euler_rate_matrix_inv
    roll, pitch = 0.05, 0.35
    c = AdaptiveMrise(NOMINAL, load_gains("mrise").with_overrides(yaw_consistent_mix=consistent_mix,
                                                                   back_calc_rate_1_s=0.0,
                                                                   torque_scale_filter_s=0.0))
    est = _estimate(q=quat_from_euler(roll, pitch, 0.0), p=(0.0, 0.0, -4.0))
    c.update(0.0, est, _hover_ref())
    from offboard.controllers import amrise as k
    c.state[0, k.S_FV:k.S_FV + 3] = (0.0, 0.0, 3.0 * G)            # F_V beyond the top: thrust saturates
    c.state[0, k.S_TAU:k.S_TAU + 3] = (2.0, -3.0, 8.0)             # a yaw demand the mixer cannot give there
    cmd = c.update(2e-3, est, _hover_ref())
    _, torque = Mixer([NOMINAL]).wrench(cmd.motor_speed_cmd_rad_s)
    body_acc = torque[0] / np.asarray(NOMINAL.inertia_kg_m2)
    euler_acc = np.linalg.solve(euler_rate_matrix_inv(roll, pitch), body_acc)     # W (I^-1 tau), at zero rates
    return euler_acc, c.signals()["tau_Omega"][0], bool(c.signals()["saturated"][0])


def test_a_yaw_the_mixer_cuts_takes_its_roll_and_pitch_part_with_it():
    """Pitched 0.35 rad at full thrust with a large yaw demand: the mixer drops the body z torque. Without the option
    the roll/pitch part that W^-1 adds for that yaw is still realised, so roll and pitch get Euler accelerations the
    law never asked for (the leak is -sin(theta) psi_ddot on body x); with it they get exactly tau_Omega's roll and
    pitch, and only the yaw falls short."""
    leak, leak_tau, sat_off = _saturated_pitched_step(False)
    kept, tau, sat_on = _saturated_pitched_step(True)
    assert sat_off and sat_on
    assert np.max(np.abs(leak[:2] - leak_tau[:2])) > 0.5          # rad/s^2 of roll/pitch nobody asked for
    assert kept[:2] == pytest.approx(tau[:2], abs=1e-6)
    assert abs(kept[2]) < abs(tau[2])                              # the yaw is what the mixer cut


def test_on_a_thrust_limited_vehicle_the_heading_and_clamp_turn_a_flyaway_into_tracking():
    """Draw 300004 at +-30 % hovers at 94 % of its top motor speed (thrust / weight 1.13): yaw authority is nil
    while it climbs the helix at full thrust, its yaw error grows past 90 deg, and with phi_d, theta_d solved at psi_d the thrust
    axis turns away from F_V and it flies away (issue 25). Solved at the measured yaw, with tau_Omega clamped at
    the mixer's reach, the same gains track it within a few cm."""
    from offboard.sim.inputs import disturbance_from_spec, true_vehicles
    from offboard.sim.protocol import get_protocol
    from offboard.trajectories.segments import WithTakeoff
    from offboard.trajectories.spec import from_spec
    protocol, trajectory = get_protocol("realistic"), WithTakeoff(from_spec("helix:z=2"))
    offset = trajectory.takeoff_duration_s
    true = true_vehicles(NOMINAL, 0.3, 1, 300004)
    rms = {}
    for fixed in (False, True):
        gains = load_gains("mrise").with_overrides(tilt_heading="measured" if fixed else "desired",
                                                    authority_clamp=fixed, yaw_consistent_mix=fixed,
                                                    yaw_error_max_rad=0.5 if fixed else math.inf,
                                                    torque_scale_filter_s=1.0 if fixed else 0.0)
        r = simulate(Mrise(NOMINAL, gains), trajectory, true_params=true, duration_s=offset + 30.0,
                     disturbance=disturbance_from_spec("paper:0.5:15", protocol, offset), sensors=protocol.sensors,
                     start="ground", seed=300004, windows=((offset + 5.0, offset + 30.0),))
        rms[fixed] = (bool(r.diverged[0]), float(next(iter(r.metrics.values()))["pos_rms_m"][0]))
    assert rms[False][0]
    assert not rms[True][0] and rms[True][1] < 0.10


def _hover_torque_scale(true, filter_s: float) -> float:
    """The torque scale after 8 s of noise-free hover from on the reference, on vehicle `true`."""
    from offboard.trajectories.spec import from_spec
    gains = load_gains("mrise").with_overrides(torque_scale_filter_s=filter_s)
    c = Mrise(NOMINAL, gains)
    r = simulate(c, from_spec("hover"), true_params=true, duration_s=8.0, record_every=0, signals_every=0)
    assert not r.diverged[0]
    return float(c.signals()["torque_scale"][0])


def test_the_torque_scale_measures_the_rotors_thrust_shortfall():
    """rho settles at nominal over true thrust effectiveness where that is above 1 (rotors at 0.7 of their thrust
    coefficient: 1 / 0.7), at 1 on the nominal vehicle and on a light one (one-sided), and is 1 when off."""
    import dataclasses
    weak = dataclasses.replace(NOMINAL, thrust_coeff_n_s2_per_rad2=0.7 * NOMINAL.thrust_coeff_n_s2_per_rad2)
    light = dataclasses.replace(NOMINAL, mass_kg=0.8 * NOMINAL.mass_kg)
    assert _hover_torque_scale(weak, 1.0) == pytest.approx(1.0 / 0.7, rel=0.01)
    assert _hover_torque_scale(NOMINAL, 1.0) == pytest.approx(1.0, abs=0.005)
    assert _hover_torque_scale(light, 1.0) == 1.0
    assert _hover_torque_scale(weak, 0.0) == 1.0


def test_the_torque_scale_multiplies_the_body_torque_only():
    """With rho forced to 1.5 the commanded torque is 1.5 times the one of rho = 1 (unsaturated hover, tilted),
    and the thrust and rate setpoint are the same."""
    from offboard.controllers import amrise as k
    est = _estimate(q=quat_from_euler(0.1, -0.05, 0.3), omega=(0.2, -0.1, 0.05))
    cmds = []
    for rho in (1.0, 1.5):
        c = Mrise(NOMINAL, load_gains("mrise").with_overrides(torque_scale_filter_s=1e9))   # rho kept where set
        c.update(0.0, est, _hover_ref())
        c.state[0, k.S_RHO] = rho
        cmds.append(c.update(2e-3, est, _hover_ref()))
    assert not cmds[0].saturated[0] and not cmds[1].saturated[0]
    assert cmds[1].torque_flu_nm[0] == pytest.approx(1.5 * cmds[0].torque_flu_nm[0], rel=1e-3)
    assert cmds[1].thrust_n[0] == pytest.approx(cmds[0].thrust_n[0], rel=1e-12)
    assert cmds[1].rates_sp_flu[0] == pytest.approx(cmds[0].rates_sp_flu[0], rel=1e-12)
    assert np.abs(cmds[0].torque_flu_nm[0]).max() > 1e-3


@pytest.mark.parametrize("seed", [300004, 300016])
def test_on_weak_rotors_the_torque_scale_keeps_the_tuned_rows_flights(seed):
    """The two 30 % draws the tuned MRISE rows lost in the comparison (issue 25) have rotors at 0.64-0.65 of the
    nominal thrust effectiveness and 0.60-0.61 of its roll effectiveness: the attitude loop runs at 0.6 of its
    gain, the mixer stays saturated and drops yaw. The tuned adaptive file flies them with the torque scale within
    the comparison's 10 cm, and better than with it off."""
    from offboard.sim.inputs import disturbance_from_spec, true_vehicles
    from offboard.sim.protocol import get_protocol
    from offboard.trajectories.segments import WithTakeoff
    from offboard.trajectories.spec import from_spec
    from scenarios.compare import TUNED_DIR
    protocol, trajectory = get_protocol("realistic"), WithTakeoff(from_spec("helix:z=2"))
    offset = trajectory.takeoff_duration_s
    true = true_vehicles(NOMINAL, 0.3, 1, seed)
    base = load_gains(TUNED_DIR / "amrise.toml")
    assert base.torque_scale_filter_s > 0.0
    rms = {}
    for filter_s in (0.0, base.torque_scale_filter_s):
        r = simulate(AdaptiveMrise(NOMINAL, base.with_overrides(torque_scale_filter_s=filter_s)), trajectory,
                     true_params=true, duration_s=offset + 30.0, sensors=protocol.sensors, start="ground",
                     disturbance=disturbance_from_spec("paper:0.5:15", protocol, offset), seed=seed,
                     windows=((offset + 5.0, offset + 30.0),), record_every=0, signals_every=0)
        assert not r.grounded[0]
        rms[filter_s] = float(next(iter(r.metrics.values()))["pos_rms_m"][0])
    on = rms[base.torque_scale_filter_s]
    assert on < 0.10 and on < rms[0.0]
