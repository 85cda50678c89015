"""Adaptive modified RISE (Kidambi et al., CDC 2023) and its non-adaptive MRISE baseline.

The law as read in control-law.md section 3 (typos fixed; every choice is in docs/control-law-choices.md):

  position   xi1 = P - P_d,  xi2 = (V - V_d) + k1 xi1,  eta1 = (V_dot - a_d) + (k1 + k2)(V - V_d) + k1 k2 xi1
             dF_V/dt = -alpha_F ||F_V|| s(eta1) - (alpha1 + 1) eta1 - lambda_hat_1 o s(eta1)           eq. (FV)
             dlambda_hat_1i/dt = beta1 eta1i s(eta1i)                          eq. (lamda1hatdot), typo 9
  thrust     T = m ||F_V||, phi_d, theta_d from the 3-vector F_V and psi_d (typo 11), tilt-limited, F_z > 0;
             a second-order command filter gives phi_d, theta_d and their first two derivatives. With
             tilt_heading = "measured", phi_d, theta_d are solved at the measured yaw psi instead, so that
             R(phi_d, theta_d, psi) e3 is along F_V whatever the yaw error (control-law-choices.md section 5)
  attitude   xi3 = omega - omega_d (psi wrapped), xi4 = xi3_dot + k3 xi3,
             eta2 = (omega_ddot - omega_d_ddot) + (k3 + k4)(omega_dot - omega_d_dot) + k3 k4 xi3
             dtau_Omega/dt = -alpha_tau ||tau_Omega|| s(eta2) - (alpha2 + 1) eta2 - lambda_hat_2 o s(eta2)  eq. (tauomega)
             dlambda_hat_2i/dt = beta2 eta2i s(eta2i)                                         eq. (lamda2hatdot)
  torque     "consistent": omega_dot = W Omega, omega_ddot = W_dot Omega + W Omega_dot, torque = I W^-1 tau_Omega;
             "paper": omega_dot = Omega, omega_ddot = Omega_dot, torque = I tau_Omega (eq. (x3) read literally)

with s(x) = tanh(kappa x) elementwise (paper, "Simulation Results"), a projection of lambda-hat onto
[lambda_min, lambda_max] and optional sigma-leakage,
and back-calculation anti-windup of F_V and tau_Omega towards what the nominal mixer realised. F_V, tau_Omega,
lambda-hat and the command filter are controller states, integrated at each update over t - t_previous.

V_dot comes from `Estimate.a_enu` (accelerometer), Omega_dot from `Estimate.omega_dot_flu` (filtered gyro
derivative): the caller supplies both, so the same code runs in-process and behind MAVLink.

All per-step arithmetic, the mixer included, is one numba kernel over the batch; the classes hold the arrays.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, LoopKernel, Reference
from offboard.controllers.filters import second_order_step
from offboard.controllers.gain_checks import Finding, check_gains
from offboard.controllers.gains import AmriseGains
from offboard.controllers.rate_path import rate_lag_coefficients
from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.mixer import Mixer, mix_one, realised_one, speed_from_s
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.px4_control import RateGains
from sitl_plant.vehicle.rotations import euler_from_quat_rpy, quat_from_euler_wxyz, wrap_pi

# --- packed gain / nominal-parameter vector ---------------------------------------------------------------------
(G_K1, G_K2, G_A1, G_AF, G_KAP1, G_B1, G_L1MAX, G_SIG1, G_L10,
 G_K3, G_K4, G_A2, G_AT, G_KAP2, G_B2, G_L2MAX, G_SIG2, G_L20) = (0, 1, 2, 3, 4, 5, 6, 7, 8,
                                                                  11, 12, 13, 14, 15, 16, 17, 18, 19)
G_WN, G_ZETA, G_TANTILT, G_FZMIN, G_AW, G_ADAPT, G_CONSISTENT = 22, 23, 24, 25, 26, 27, 28
G_MASS, G_INERTIA = 29, 30                          # nominal m [kg], 30:33 diag(I) [kg m^2]
G_TSCALE, G_QSCALE, G_SMIN, G_UMAX = 33, 34, 37, 38  # nominal mixer: thrust scale, 34:37 torque scales, s_min, u_max
G_GRAVITY, G_DRAG = 39, 40                          # nominal g [m/s^2], 40:43 K_d / m [1/s]
G_TORQUE_APPLIED = 43                               # 1: the vehicle realises our torque, 0: set_torque_applied(False)
G_L1MIN, G_L2MIN = 44, 45                           # projection floors of lambda_hat_1, lambda_hat_2
G_LAG_A, G_LAG_B = 46, 49                           # 46:49, 49:52 the vehicle's rate-loop lag a / t + b [s] (rate_path)
G_DZ1, G_DZ2 = 52, 53                               # adaptation dead-zones on |eta1|, |eta2| (0: off, the paper)
G_MEASURED_HEADING = 54                             # 1: phi_d, theta_d solved at the measured psi, 0: at psi_d
G_AUTH = 55                                         # 55:58 |tau_Omega_k| bounds [rad/s^2]; inf: no clamp
G_YAW_EMAX = 58                                     # bound on the yaw error the law sees [rad]; inf: none
G_YAW_MIX = 59                                      # 1: the yaw's W^-1 roll/pitch part cut with the yaw (_mix)
G_EFF_TAU, G_EFF_MAX = 60, 61                       # torque-scale filter time constant [s] (0: off), its cap
G_DIM = 62

# --- state columns (per vehicle) --------------------------------------------------------------------------------
S_FV, S_TAU, S_LAM1, S_LAM2 = 0, 3, 6, 9   # F_V [m/s^2], tau_Omega [rad/s^2], lambda_hat_1, lambda_hat_2
S_CF = 12                                  # command filter: phi_d, phi_d_dot, theta_d, theta_d_dot
S_AWF, S_AWT = 16, 19                      # back-calculation errors of the previous step (realised - commanded)
S_RHO = 22                                 # torque scale: filtered ||F_V|| over the nominal vehicle's need, >= 1
S_DIM = 23

# --- output columns (per vehicle): command fields and logged signals --------------------------------------------
O_XI1, O_XI2, O_ETA1, O_XI3, O_XI4, O_ETA2 = 0, 3, 6, 9, 12, 15
O_THRUST, O_PHI_RAW, O_THETA_RAW, O_TILT = 18, 19, 20, 21
O_OMD, O_OMD_DOT, O_OMD_DDOT = 22, 25, 28  # omega_d = (phi_d, theta_d, psi_d) filtered, and derivatives
O_TORQUE, O_U, O_SAT, O_QSP, O_RSP = 31, 34, 38, 39, 43
O_DIM = 46

# --- logged signals, in signals() order: (name, "out" | "state", first column, width, 0/1 flag); width 1 is (N,)
SIGNALS: tuple[tuple[str, str, int, int, bool], ...] = (
    ("xi1", "out", O_XI1, 3, False), ("xi2", "out", O_XI2, 3, False), ("eta1", "out", O_ETA1, 3, False),
    ("xi3", "out", O_XI3, 3, False), ("xi4", "out", O_XI4, 3, False), ("eta2", "out", O_ETA2, 3, False),
    ("omega_d", "out", O_OMD, 3, False), ("omega_d_dot", "out", O_OMD_DOT, 3, False),
    ("omega_d_ddot", "out", O_OMD_DDOT, 3, False),
    ("F_V", "state", S_FV, 3, False), ("tau_Omega", "state", S_TAU, 3, False),
    ("lambda_hat_1", "state", S_LAM1, 3, False), ("lambda_hat_2", "state", S_LAM2, 3, False),
    ("thrust", "out", O_THRUST, 1, False), ("phi_d_raw", "out", O_PHI_RAW, 1, False),
    ("theta_d_raw", "out", O_THETA_RAW, 1, False), ("phi_d", "out", O_OMD, 1, False),
    ("theta_d", "out", O_OMD + 1, 1, False), ("tilt_limited", "out", O_TILT, 1, True),
    ("saturated", "out", O_SAT, 1, True), ("torque_scale", "state", S_RHO, 1, False),
)


@njit(cache=True)
def thrust_attitude(fx: float, fy: float, fz: float, yaw: float, tan_tilt: float, fz_min: float):
    """Tilt-limited thrust acceleration and desired roll/pitch from the 3-vector F_V and psi_d (typo 11 fixed).

    F_z is floored at fz_min (> 0), then the horizontal part is scaled so that its angle from world z is at most
    atan(tan_tilt). Returns (fx, fy, fz, ||F||, phi_d, theta_d, limited) with R(phi_d, theta_d, psi_d) e3 ||F|| = F.
    """
    limited = fz < fz_min
    fz = max(fz, fz_min)
    h, h_max = math.sqrt(fx * fx + fy * fy), fz * tan_tilt
    if h > h_max:
        fx, fy, limited = fx * h_max / h, fy * h_max / h, True
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    cy, sy = math.cos(yaw), math.sin(yaw)
    phi = math.asin(min(1.0, max(-1.0, (fx * sy - fy * cy) / fn)))
    theta = math.atan2(fx * cy + fy * sy, fz)
    return fx, fy, fz, fn, phi, theta, limited


@njit(cache=True)
def _attitude_setpoint(phi_d, theta_d, heading, yaw_d):
    """q_sp (w, x, y, z): the attitude whose thrust axis is R(phi_d, theta_d, heading) e3 and whose yaw is psi_d
    (heading = psi_d: the Euler setpoint itself)."""
    if heading == yaw_d:
        return quat_from_euler_wxyz(phi_d, theta_d, yaw_d)
    ch, sh, cph, sph = math.cos(heading), math.sin(heading), math.cos(phi_d), math.sin(phi_d)
    bx = ch * math.sin(theta_d) * cph + sh * sph          # R_z(heading) R_y(theta_d) R_x(phi_d) e3
    by = sh * math.sin(theta_d) * cph - ch * sph
    bz = math.cos(theta_d) * cph
    cy, sy = math.cos(yaw_d), math.sin(yaw_d)
    return quat_from_euler_wxyz(math.asin(min(1.0, max(-1.0, bx * sy - by * cy))),
                                math.atan2(bx * cy + by * sy, bz), yaw_d)


@njit(cache=True)
def _rise_update(st, base, lam0, eta, norm, g, gi, lam_min, dz, dt, adapt, aw_base, aw_gain, o, o_eta):
    """One RISE integrator (F_V or tau_Omega) and its lambda-hat, per axis; lambda-hat projected onto
    [lam_min, lambda_max] after each step (docs/control-law-choices.md section 7). The adaptation term
    beta eta s(eta) acts only where |eta| > dz (a dead-zone at the sensor-noise level, section 12; dz = 0: the
    paper's law); the leakage always acts.

    gi indexes (alpha, alpha_F or alpha_tau, kappa, beta, lambda_max, sigma, lambda_0[3]) in g.
    """
    alpha, alpha_n, kappa, beta, lam_max, sigma = g[gi], g[gi + 1], g[gi + 2], g[gi + 3], g[gi + 4], g[gi + 5]
    for k in range(3):
        s = math.tanh(kappa * eta[k])
        lam = st[lam0 + k]
        dot = -alpha_n * norm * s - (alpha + 1.0) * eta[k] - lam * s
        st[base + k] += dt * dot + aw_gain * st[aw_base + k]
        if adapt:
            grow = beta * eta[k] * s if abs(eta[k]) > dz else 0.0
            lam += dt * (grow - sigma * (lam - g[gi + 6 + k]))
            st[lam0 + k] = min(max(lam, lam_min), lam_max)
        o[o_eta + k] = eta[k]


@njit(cache=True)
def _euler_rates(sp, cp, st, ct, w, wdot, consistent, out):
    """omega_dot and omega_ddot (Euler-angle rates) from body rates and their derivative, into out (6,);
    sp, cp, st, ct = sin/cos of roll and pitch."""
    if not consistent:
        for k in range(3):
            out[k], out[3 + k] = w[k], wdot[k]
        return
    tt, sec2 = st / ct, 1.0 / (ct * ct)
    p, q, r = w[0], w[1], w[2]
    phid = p + sp * tt * q + cp * tt * r          # W Omega
    thd = cp * q - sp * r
    out[0], out[1], out[2] = phid, thd, (sp * q + cp * r) / ct
    # W_dot Omega + W Omega_dot
    out[3] = ((cp * tt * phid + sp * sec2 * thd) * q + (-sp * tt * phid + cp * sec2 * thd) * r
              + wdot[0] + sp * tt * wdot[1] + cp * tt * wdot[2])
    out[4] = -sp * phid * q - cp * phid * r + cp * wdot[1] - sp * wdot[2]
    out[5] = (((cp * phid * ct + sp * st * thd) * q + (-sp * phid * ct + cp * st * thd) * r) * sec2
              + (sp * wdot[1] + cp * wdot[2]) / ct)


@njit(cache=True)
def _w_inv(sp, cp, st, ct, x, consistent, out):
    """Body vector W^-1 x of an Euler-rate vector x ("consistent"), or x itself ("paper")."""
    if not consistent:
        out[0], out[1], out[2] = x[0], x[1], x[2]
        return
    out[0] = x[0] - st * x[2]
    out[1] = cp * x[1] + sp * ct * x[2]
    out[2] = -sp * x[1] + cp * ct * x[2]


@njit(cache=True)
def _rate_lead(sp, cp, st, ct, phid, thd, x, xd, consistent, g, thrust, out):
    """out += T o d/dt (W^-1 x) = T o (W^-1 xd + (d/dt W^-1) x): the lead that makes the vehicle's rate loop, a lag
    of T(t) = a / t + b per axis (`rate_path`), track the body rates W^-1 x; x, xd the Euler-rate reference and its
    derivative, phid, thd the measured roll and pitch rates, t the normalised collective of `thrust`."""
    t = max(math.sqrt(max(thrust, 0.0) / g[G_TSCALE]), math.sqrt(g[G_SMIN]), 1e-3)
    lead = np.empty(3)
    _w_inv(sp, cp, st, ct, xd, consistent, lead)
    if consistent:
        lead[0] += -ct * thd * x[2]
        lead[1] += -sp * phid * x[1] + (cp * ct * phid - sp * st * thd) * x[2]
        lead[2] += -cp * phid * x[1] - (sp * ct * phid + cp * st * thd) * x[2]
    for k in range(3):
        out[k] += (g[G_LAG_A + k] / t + g[G_LAG_B + k]) * lead[k]


@njit(cache=True)
def _remix_yaw_consistent(st, o, g, thrust, sp, cp, stt, ct, s_arr, rho):
    """The torque I W^-1 tau_Omega realises psi_ddot only with its body z part *and* the roll/pitch part W^-1 adds
    for it when tilted (-sin(theta) psi_ddot on body x, sin(phi) cos(theta) psi_ddot on body y). When the mixer cuts
    the z part (roll and pitch saturate at the top, or yaw does not fit), that roll/pitch part alone is a roll and
    pitch disturbance. Here the yaw Euler acceleration is brought down to what the realised body z torque gives,
    psi_ddot' = (tau_z / I_z + sin(phi) tau_theta) / (cos(phi) cos(theta)), the body x, y torques recomputed from
    (tau_phi, tau_theta, psi_ddot') and the command mixed again: twice, the second time with the yaw of the first
    (removing the roll/pitch part can leave room for more yaw). Commanded torque (o[O_TORQUE]) unchanged, so the
    back-calculation sees the yaw shortfall in the yaw channel alone; the step stays `saturated` (realised differs
    from commanded) even when the final mix fits."""
    bz = o[O_TORQUE + 2]
    controls, body = np.empty(4), np.empty(3)
    for it in range(2):
        realised_one(s_arr, controls)
        real_z = controls[2] * g[G_QSCALE + 2]
        psi_dd = (real_z / (rho * g[G_INERTIA + 2]) + sp * st[S_TAU + 1]) / (cp * ct)
        _w_inv(sp, cp, stt, ct, (st[S_TAU], st[S_TAU + 1], psi_dd), True, body)
        mix_one(rho * g[G_INERTIA] * body[0] / g[G_QSCALE], rho * g[G_INERTIA + 1] * body[1] / g[G_QSCALE + 1],
                (bz if it == 0 else real_z) / g[G_QSCALE + 2], thrust / g[G_TSCALE], g[G_SMIN], s_arr)


@njit(cache=True)
def _mix(st, o, g, thrust, fvec, fn, limited, sp, cp, stt, ct, consistent, s_arr, rho):
    """Nominal mixer (yaw-first desaturation) and the back-calculation errors for the next step. On the rate path
    (torque not applied) only the thrust is allocated: the vehicle's own rate loop decides the torque, so thrust
    lowered here to make room for our torque would pull F_V down for a shortfall that never happens."""
    w = g[G_TORQUE_APPLIED]      # 1 or 0
    sat = mix_one(w * o[O_TORQUE] / g[G_QSCALE], w * o[O_TORQUE + 1] / g[G_QSCALE + 1],
                  w * o[O_TORQUE + 2] / g[G_QSCALE + 2], thrust / g[G_TSCALE], g[G_SMIN], s_arr)
    if sat and w != 0.0 and consistent and g[G_YAW_MIX] != 0.0:
        _remix_yaw_consistent(st, o, g, thrust, sp, cp, stt, ct, s_arr, rho)
    for m in range(4):
        o[O_U + m] = speed_from_s(s_arr[m], g[G_UMAX])
    o[O_SAT] = 1.0 if sat else 0.0
    d_acc = (0.25 * (s_arr[0] + s_arr[1] + s_arr[2] + s_arr[3]) * g[G_TSCALE] - thrust) / g[G_MASS]
    for k in range(3):
        st[S_AWF + k] = d_acc * fvec[k] / fn + fvec[k] - st[S_FV + k] if (sat or limited) else 0.0
        st[S_AWT + k] = 0.0
    if sat and w != 0.0:
        real = (0.5 * (s_arr[3] - s_arr[1]), 0.5 * (s_arr[0] - s_arr[2]),
                0.25 * (s_arr[0] - s_arr[1] + s_arr[2] - s_arr[3]))
        da = np.empty(3)   # body angular-acceleration shortfall [rad/s^2]
        for k in range(3):
            da[k] = (real[k] * g[G_QSCALE + k] - o[O_TORQUE + k]) / (rho * g[G_INERTIA + k])
        if consistent:     # W da: the same shortfall in tau_Omega (Euler-acceleration) units
            st[S_AWT] = da[0] + sp * stt / ct * da[1] + cp * stt / ct * da[2]
            st[S_AWT + 1] = cp * da[1] - sp * da[2]
            st[S_AWT + 2] = (sp * da[1] + cp * da[2]) / ct
        else:
            for k in range(3):
                st[S_AWT + k] = da[k]


@njit(cache=True)
def _ground_hold(st, g, ad, v):
    """Held on the ground, after the position update: the lateral F_V at its take-off value a_d + K_d V / m, F_V_z
    integrated by eq. (FV) but never below g + a_d,z + K_d,z V_z / m (one-sided: a vehicle weaker than nominal
    builds thrust until it lifts off, and the ground cannot wind it down), tau_Omega = 0 (the ground holds the
    attitude, so integrating would only wind up). lambda-hat is frozen by the caller."""
    for k in range(3):
        st[S_TAU + k], st[S_AWT + k] = 0.0, 0.0
    st[S_FV], st[S_FV + 1], st[S_AWF], st[S_AWF + 1] = 0.0, 0.0, 0.0, 0.0
    st[S_FV + 2] = max(st[S_FV + 2], g[G_GRAVITY] + ad[2] + g[G_DRAG + 2] * v[2])


@njit(cache=True)
def _torque_scale_update(st, g, ad, v, dt):
    """The torque scale rho (docs/control-law-choices.md section 14): ||F_V|| over the acceleration the nominal
    vehicle needs for the reference, ||g e3 + a_d + K_d V / m||, low-passed with time constant g[G_EFF_TAU] and
    kept in [1, g[G_EFF_MAX]]. In flight F_V settles where the true thrust gives that acceleration, so rho
    estimates nominal over true thrust effectiveness; the rotors' thrust coefficient, whose shortfall that mostly
    is, scales their roll and pitch torque the same way. One-sided: a light vehicle (rho < 1) has no stronger
    torque for it."""
    need = math.sqrt((ad[0] + g[G_DRAG] * v[0]) ** 2 + (ad[1] + g[G_DRAG + 1] * v[1]) ** 2
                     + (g[G_GRAVITY] + ad[2] + g[G_DRAG + 2] * v[2]) ** 2)
    ratio = math.sqrt(st[S_FV] ** 2 + st[S_FV + 1] ** 2 + st[S_FV + 2] ** 2) / max(need, 1e-6)
    rho = st[S_RHO] + min(dt / g[G_EFF_TAU], 1.0) * (ratio - st[S_RHO])
    st[S_RHO] = min(max(rho, 1.0), g[G_EFF_MAX])


@njit(cache=True)
def _step_one(st, o, g, dt, pd, vd, ad, yaw_d, yaw_rate_d, yaw_acc_d, p, v, a, q, w, wdot, s_arr, tmp, held):
    adapt, consistent = g[G_ADAPT] != 0.0 and not held, g[G_CONSISTENT] != 0.0
    dt_att = 0.0 if held else dt               # on the ground the attitude loop does not integrate
    aw_gain = min(g[G_AW] * dt, 1.0)
    k1, k2, k3, k4 = g[G_K1], g[G_K2], g[G_K3], g[G_K4]
    # --- position loop, eqs. (xi1), (xi2), (eta1), (FV), (lamda1hatdot)
    eta = tmp[0:3]
    for k in range(3):
        ep, ev = p[k] - pd[k], v[k] - vd[k]
        o[O_XI1 + k], o[O_XI2 + k] = ep, ev + k1 * ep
        eta[k] = (a[k] - ad[k]) + (k1 + k2) * ev + k1 * k2 * ep
    fv_norm = math.sqrt(st[S_FV] ** 2 + st[S_FV + 1] ** 2 + st[S_FV + 2] ** 2)
    _rise_update(st, S_FV, S_LAM1, eta, fv_norm, g, G_A1, g[G_L1MIN], g[G_DZ1], dt, adapt, S_AWF, aw_gain, o, O_ETA1)
    if held:
        _ground_hold(st, g, ad, v)
    elif g[G_EFF_TAU] > 0.0:
        _torque_scale_update(st, g, ad, v, dt)
    rho = st[S_RHO] if g[G_EFF_TAU] > 0.0 else 1.0
    # --- thrust and desired attitude, command filter
    phi, theta, psi = euler_from_quat_rpy(q)
    heading = psi if g[G_MEASURED_HEADING] != 0.0 else yaw_d
    fx, fy, fz, fn, phi_raw, theta_raw, limited = thrust_attitude(st[S_FV], st[S_FV + 1], st[S_FV + 2], heading,
                                                                  g[G_TANTILT], g[G_FZMIN])
    thrust = g[G_MASS] * fn
    if held:                                   # the command filter at rest on the raw angles until lift-off
        st[S_CF], st[S_CF + 1], st[S_CF + 2], st[S_CF + 3] = phi_raw, 0.0, theta_raw, 0.0
    ph, phd, phdd = second_order_step(st[S_CF], st[S_CF + 1], phi_raw, dt_att, g[G_WN], g[G_ZETA])
    th, thd, thdd = second_order_step(st[S_CF + 2], st[S_CF + 3], theta_raw, dt_att, g[G_WN], g[G_ZETA])
    st[S_CF], st[S_CF + 1], st[S_CF + 2], st[S_CF + 3] = ph, phd, th, thd
    # --- attitude loop, eqs. (xi3), (xi4), (eta2), (tauomega), (lamda2hatdot)
    sp, cp, sth, cth = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    rates = tmp[3:9]
    _euler_rates(sp, cp, sth, cth, w, wdot, consistent, rates)
    e = (phi - ph, theta - th, min(max(wrap_pi(psi - yaw_d), -g[G_YAW_EMAX]), g[G_YAW_EMAX]))
    ed = (rates[0] - phd, rates[1] - thd, rates[2] - yaw_rate_d)
    edd = (rates[3] - phdd, rates[4] - thdd, rates[5] - yaw_acc_d)
    for k in range(3):
        o[O_XI3 + k], o[O_XI4 + k] = e[k], ed[k] + k3 * e[k]
        eta[k] = edd[k] + (k3 + k4) * ed[k] + k3 * k4 * e[k]
    tau_norm = math.sqrt(st[S_TAU] ** 2 + st[S_TAU + 1] ** 2 + st[S_TAU + 2] ** 2)
    _rise_update(st, S_TAU, S_LAM2, eta, tau_norm, g, G_A2, g[G_L2MIN], g[G_DZ2], dt_att, adapt, S_AWT,
                 min(g[G_AW] * dt_att, 1.0), o,
                 O_ETA2)
    for k in range(3):                         # the authority clamp (inf when off), at the scaled effectiveness
        bound = g[G_AUTH + k] / rho
        st[S_TAU + k] = min(max(st[S_TAU + k], -bound), bound)
    # --- body torque I W^-1 tau_Omega, rate setpoint W^-1 (omega_d_dot - k3 xi3) (+ its lead on the rate path),
    # attitude setpoint
    body = tmp[9:12]
    _w_inv(sp, cp, sth, cth, st[S_TAU:S_TAU + 3], consistent, body)
    for k in range(3):
        o[O_TORQUE + k] = rho * g[G_INERTIA + k] * body[k]
        tmp[12 + k] = (phd, thd, yaw_rate_d)[k] - k3 * e[k]
        tmp[15 + k] = (phdd, thdd, yaw_acc_d)[k] - k3 * ed[k]
    _w_inv(sp, cp, sth, cth, tmp[12:15], consistent, body)
    if g[G_TORQUE_APPLIED] == 0.0:
        _rate_lead(sp, cp, sth, cth, rates[0], rates[1], tmp[12:15], tmp[15:18], consistent, g, thrust, body)
    q_sp = _attitude_setpoint(ph, th, heading, yaw_d)
    for k in range(4):                         # element by element: a slice copy compiles numba's shape-error text
        o[O_QSP + k] = q_sp[k]
    for k in range(3):
        o[O_RSP + k] = body[k]
    o[O_THRUST], o[O_PHI_RAW], o[O_THETA_RAW], o[O_TILT] = thrust, phi_raw, theta_raw, 1.0 if limited else 0.0
    o[O_OMD], o[O_OMD + 1], o[O_OMD + 2] = ph, th, yaw_d
    o[O_OMD_DOT], o[O_OMD_DOT + 1], o[O_OMD_DOT + 2] = phd, thd, yaw_rate_d
    o[O_OMD_DDOT], o[O_OMD_DDOT + 1], o[O_OMD_DDOT + 2] = phdd, thdd, yaw_acc_d
    _mix(st, o, g, thrust, (fx, fy, fz), fn, limited, sp, cp, sth, cth, consistent, s_arr, rho)


@njit(cache=True)
def amrise_kernel(state, out, g, dt, pd, vd, ad, yaw_d, yaw_rate_d, yaw_acc_d, p, v, a, q, w, wdot, held):
    """One control step of dt [s] for every vehicle: integrates `state` (N, S_DIM), writes `out` (N, O_DIM).
    Vehicles with held[i] (on the ground) integrate only F_V_z, one-sided (`_ground_hold`)."""
    s_arr = np.empty(4)
    tmp = np.empty(18)
    for i in range(state.shape[0]):
        _step_one(state[i], out[i], g, dt, pd, vd, ad, yaw_d, yaw_rate_d, yaw_acc_d, p[i], v[i], a[i], q[i], w[i],
                  wdot[i], s_arr, tmp, held[i])


def pack_gains(gains: AmriseGains, nominal: VehicleParams, mixer: Mixer) -> np.ndarray:
    """The kernel's gain / nominal-parameter vector (layout G_*)."""
    g = np.zeros(G_DIM)
    for base, names in ((G_K1, ("k1", "k2", "alpha1", "alpha_f", "kappa1", "beta1", "lambda1_max", "sigma1")),
                        (G_K3, ("k3", "k4", "alpha2", "alpha_tau", "kappa2", "beta2", "lambda2_max", "sigma2"))):
        g[base:base + 8] = [getattr(gains, n) for n in names]
    g[G_L10:G_L10 + 3], g[G_L20:G_L20 + 3] = gains.lambda1_0, gains.lambda2_0
    g[G_WN], g[G_ZETA] = gains.omega_n_rad_s, gains.zeta
    g[G_TANTILT], g[G_FZMIN] = math.tan(math.radians(gains.tilt_max_deg)), gains.thrust_acc_min_m_s2
    g[G_AW], g[G_ADAPT] = gains.back_calc_rate_1_s, float(gains.adapt)
    g[G_CONSISTENT] = float(gains.kinematics == "consistent")
    g[G_MASS], g[G_INERTIA:G_INERTIA + 3] = nominal.mass_kg, nominal.inertia_kg_m2
    g[G_TSCALE], g[G_QSCALE:G_QSCALE + 3] = mixer.thrust_scale_n[0], mixer.torque_scale_nm[0]
    g[G_SMIN], g[G_UMAX] = mixer.s_min[0], mixer.u_max[0]
    g[G_GRAVITY], g[G_DRAG:G_DRAG + 3] = nominal.gravity_m_s2, np.asarray(nominal.drag_n_per_m_s) / nominal.mass_kg
    g[G_TORQUE_APPLIED] = 1.0
    g[G_L1MIN], g[G_L2MIN] = gains.lambda1_min, gains.lambda2_min
    g[G_DZ1], g[G_DZ2] = gains.deadzone1, gains.deadzone2
    g[G_MEASURED_HEADING] = float(gains.tilt_heading == "measured")
    # half the mixer's torque range (|r|, |p|, |y| <= 1/2 at half thrust) over the nominal inertia
    g[G_AUTH:G_AUTH + 3] = (0.5 * mixer.torque_scale_nm[0] / np.asarray(nominal.inertia_kg_m2)
                            if gains.authority_clamp else math.inf)
    g[G_LAG_A:G_LAG_A + 3], g[G_LAG_B:G_LAG_B + 3] = rate_lag_coefficients(nominal)
    g[G_YAW_EMAX], g[G_YAW_MIX] = gains.yaw_error_max_rad, float(gains.yaw_consistent_mix)
    g[G_EFF_TAU], g[G_EFF_MAX] = gains.torque_scale_filter_s, gains.torque_scale_max
    return g


# Finite-difference step for the command filter's initial rates at reset [s].
_RESET_FD_S = 1e-4


@njit(cache=True)
def command_filter_start(fv: np.ndarray, jerk: np.ndarray, yaw: float, yaw_rate: float, tan_tilt: float,
                         fz_min: float, fd_s: float) -> np.ndarray:
    """(N, 4) phi_d, phi_d_dot, theta_d, theta_d_dot of `reset` for each row of F_V (N, 3): the desired roll /
    pitch and their rates by a forward difference of fd_s [s] along the reference jerk and yaw rate. One call for
    the batch (a Python loop of two numba calls a row was a third of a linearisation, offboard.analysis)."""
    out = np.empty((fv.shape[0], 4))
    for i in range(fv.shape[0]):
        now = thrust_attitude(fv[i, 0], fv[i, 1], fv[i, 2], yaw, tan_tilt, fz_min)
        ahead = thrust_attitude(fv[i, 0] + fd_s * jerk[0], fv[i, 1] + fd_s * jerk[1], fv[i, 2] + fd_s * jerk[2],
                                yaw + fd_s * yaw_rate, tan_tilt, fz_min)
        out[i, 0], out[i, 1] = now[4], (ahead[4] - now[4]) / fd_s
        out[i, 2], out[i, 3] = now[5], (ahead[5] - now[5]) / fd_s
    return out


class AdaptiveMrise(Controller):
    """Adaptive MRISE for N vehicles, with the nominal parameters and mixer it was built with.

    States (N, ...) are the columns S_* of `state`: F_V, tau_Omega, lambda-hat 1 and 2, the command filter and
    the anti-windup errors. `update()` on a fresh controller (or with another batch size) resets it first.
    """

    name = "amrise"

    def __init__(self, nominal: VehicleParams, gains: AmriseGains) -> None:
        self.nominal = nominal
        self.gains = gains
        self.mixer = Mixer(nominal)
        self._g = pack_gains(gains, nominal, self.mixer)
        self.state = np.zeros((0, S_DIM))
        self._out = np.zeros((0, O_DIM))
        self._held = np.zeros(0, dtype=np.bool_)   # (N,) on the ground: integrators held (set_ground_hold)
        self._t_prev: float | None = None

    def reset(self, n: int, t: float, est: Estimate, ref: Reference) -> None:
        """F_V(0) = g e3 + a_d(0) + K_d V(0) / m (nominal), tau_Omega(0) = 0, lambda-hat(0) from the gains, the
        command filter at the desired roll/pitch with the rates implied by the reference jerk and yaw rate."""
        g, nom = self._g, self.nominal
        self.state = np.zeros((n, S_DIM))
        self._out = np.zeros((n, O_DIM))
        self._held = np.zeros(n, dtype=np.bool_)
        fv = (np.array([0.0, 0.0, nom.gravity_m_s2]) + ref.a_enu
              + np.asarray(nom.drag_n_per_m_s) * np.asarray(est.v_enu) / nom.mass_kg)
        self.state[:, S_FV:S_FV + 3] = fv
        self.state[:, S_LAM1:S_LAM1 + 3] = self.gains.lambda1_0
        self.state[:, S_LAM2:S_LAM2 + 3] = self.gains.lambda2_0
        self.state[:, S_RHO] = 1.0
        self.state[:, S_CF:S_CF + 4] = command_filter_start(
            np.ascontiguousarray(fv, dtype=np.float64), np.asarray(ref.jerk_enu, dtype=np.float64),
            float(ref.yaw), float(ref.yaw_rate), g[G_TANTILT], g[G_FZMIN], _RESET_FD_S)
        self._t_prev = float(t)

    def update(self, t: float, est: Estimate, ref: Reference) -> Command:
        if self._t_prev is None or self.state.shape[0] != est.n:
            self.reset(est.n, t, est, ref)
        dt = float(t) - self._t_prev
        if dt < 0:
            raise ValueError(f"{self.name}: time went backwards: t = {t} s after {self._t_prev} s")
        self._t_prev = float(t)
        amrise_kernel(self.state, self._out, self._g, dt, ref.p_enu, ref.v_enu, ref.a_enu, ref.yaw, ref.yaw_rate,
                      ref.yaw_acc, est.p_enu, est.v_enu, est.a_enu, est.q_enu_flu, est.omega_flu,
                      est.omega_dot_flu, self._held)
        o = self._out.copy()
        return Command(thrust_n=o[:, O_THRUST], torque_flu_nm=o[:, O_TORQUE:O_TORQUE + 3],
                       motor_speed_cmd_rad_s=o[:, O_U:O_U + 4], saturated=o[:, O_SAT] != 0.0,
                       q_sp_enu_flu=o[:, O_QSP:O_QSP + 4], rates_sp_flu=o[:, O_RSP:O_RSP + 3])

    def loop_kernel(self) -> LoopKernel:
        """`amrise_kernel` with the live arrays: state (N, S_DIM), outputs (N, O_DIM), gains (G_DIM,)."""
        return LoopKernel("amrise", self.state, self._out, self._g, self._held, True,
                          (O_THRUST, O_TORQUE, O_U, O_SAT, O_QSP, O_RSP))

    def set_time(self, t: float) -> None:
        self._t_prev = float(t)

    def set_ground_hold(self, on_ground: np.ndarray) -> None:
        """(N,) bool: vehicles resting on the ground. Until they lift off, their lateral F_V, tau_Omega and command
        filter are reset at every update and lambda-hat is frozen (the ground holds position and attitude, so those
        integrators would only wind up; PX4 resets its integrators while landed for the same reason), while F_V_z
        integrates eq. (FV), never below its take-off value, so that a vehicle with less thrust than nominal builds
        the thrust to lift off (as PX4's take-off ramp builds it through the vertical integrator). Applies from the
        next update."""
        held = np.array(on_ground, dtype=np.bool_).reshape(-1)
        if held.shape[0] != self.state.shape[0]:
            raise ValueError(f"{self.name}: ground hold for {held.shape[0]} vehicles, controller has "
                             f"{self.state.shape[0]} (reset first)")
        self._held = held

    def set_torque_applied(self, applied: bool, rate_gains: RateGains = RateGains()) -> None:
        """False on the body-rate path (MAVLink SET_ATTITUDE_TARGET rates + thrust, PX4 >= 1.14): the vehicle's
        rate loop makes the torque, so the nominal mixer allocates the thrust alone for the F_V back-calculation
        and tau_Omega gets none (a torque counted that nobody applies would lower the thrust: why, measured, in
        docs/control-law-choices.md). Command.motor_speed_cmd_rad_s then carries zero torque, and rates_sp_flu
        leads the vehicle's rate loop, modelled with `rate_gains` (its MC_*RATE_* parameters; default PX4's) on
        the nominal vehicle (`rate_path`; docs/control-law-choices.md section 5). Default True (the actuator
        path, in-process)."""
        self._g[G_TORQUE_APPLIED] = 1.0 if applied else 0.0
        lag = rate_lag_coefficients(self.nominal, rate_gains)
        self._g[G_LAG_A:G_LAG_A + 3], self._g[G_LAG_B:G_LAG_B + 3] = lag

    @functools.cached_property
    def findings(self) -> list[Finding]:
        """The gain checks for these gains on the nominal vehicle (+-10 % uncertainty, motor lag only); callers
        with a known sensor filter and control period call `check_gains` with them."""
        return check_gains(self.gains, self.nominal)

    def signals(self) -> dict[str, np.ndarray]:
        src = {"out": self._out.copy(), "state": self.state.copy()}   # two copies; the entries are views into them
        out = {}
        for name, array, c, width, flag in SIGNALS:
            x = src[array][:, c] if width == 1 else src[array][:, c:c + width]
            out[name] = x != 0.0 if flag else x
        return out

    def lambda_hat(self) -> dict[str, np.ndarray]:
        """lambda-hat 1 [m/s^3] and 2 [rad/s^3], (N, 3) each: signals()'s values without its other 18 copies."""
        return {"lambda_hat_1": self.state[:, S_LAM1:S_LAM1 + 3].copy(),
                "lambda_hat_2": self.state[:, S_LAM2:S_LAM2 + 3].copy()}

    def signal_layout(self) -> tuple[int, dict[str, tuple[int, int, bool]]]:
        """For a recorder (`Controller` docstring): the width of the row `signal_row` fills, and signals()'s keys
        in order -> (start, stop, 0/1 flag), their columns in that row."""
        base = {"out": 0, "state": O_DIM}
        return O_DIM + S_DIM, {name: (base[array] + c, base[array] + c + width, flag)
                               for name, array, c, width, flag in SIGNALS}

    def signal_row(self, row: np.ndarray) -> None:
        """Vehicle 0's outputs and states into `row` (O_DIM + S_DIM values): what signals() holds, in two copies
        instead of its 20 arrays (0.5 us against 7-15 us: a recorder logging every step slices the columns later)."""
        row[:O_DIM] = self._out[0]
        row[O_DIM:] = self.state[0]


class Mrise(AdaptiveMrise):
    """The non-adaptive MRISE baseline (control-law.md section 5.1): lambda-hat frozen at lambda_0.

    The variant without the alpha_F ||F_V|| and alpha_tau ||tau_Omega|| terms is the same class with
    alpha_f = alpha_tau = 0 (e.g. `make_controller("mrise", nominal, alpha_f=0, alpha_tau=0)`).
    """

    name = "mrise"

    def __init__(self, nominal: VehicleParams, gains: AmriseGains) -> None:
        super().__init__(nominal, dataclasses.replace(gains, adapt=False))
