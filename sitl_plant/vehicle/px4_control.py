"""PX4-like multicopter cascade in world ENU / body FLU: pure, batch-first, numba kernels.

Used twice: by the plant as its on-board loops (it enters the cascade at the level a MAVLink setpoint asks for:
SET_POSITION_TARGET_LOCAL_NED -> `PositionLoop`; SET_ATTITUDE_TARGET type_mask 7 -> `AttitudeLoop`; type_mask 128
-> `RateLoop`), and by the offboard PX4 baseline (`offboard.controllers.px4_cascade`) with nominal parameters.

Structure and defaults follow PX4 v1.13 (the last release that accepted SET_ACTUATOR_CONTROL_TARGET, so the one
whose normalised actuator semantics `sitl_plant.vehicle.mixer` reproduces):
- position: `PositionControl.cpp` (src/modules/mc_pos_control/PositionControl): P position with velocity
  feed-forward, PID velocity "ACC" form with derivative on the measured acceleration and acceleration feed-forward,
  body z along (a_x, a_y, g) (horizontal and vertical acceleration decoupled), tilt limit, collective thrust
  scaled by the hover thrust, vertical-priority thrust saturation with a horizontal margin, anti-windup (vertical:
  stop integrating into the saturated side; horizontal: Rundqwist tracking anti-windup). NaN means "not set"
  exactly as in PX4 (`ControlMath::addIfNotNan`).
- attitude: `AttitudeControl.cpp` (src/modules/mc_att_control/AttitudeControl) without the newer reference model
  (its "MC_REF_FF = 0 exact legacy baseline"): reduced (tilt-only) attitude, yaw blended in with MC_YAW_WEIGHT,
  rate_sp = K o 2 sign(q_e,w) q_e,vec, yaw-rate feed-forward about the world vertical, rate limits.
- rates: `RateControl.cpp` (src/lib/rate_control): P, I, FF on the rate error, D on the measured angular
  acceleration, integrator clamped, frozen towards a saturated side and attenuated by PX4's i_factor.

NED/FRD -> ENU/FLU: every law here is written on vectors and quaternions, so it carries over once its constants
are mapped. PX4's body_z is FRD +z = -thrust direction; here body z (FLU) is the thrust direction:
PX4's body_z = (-a_N, -a_E, g) normalised becomes (a_x, a_y, g) in ENU; PX4's negative "thrust_z" becomes the
positive up component T_h (1 + a_z / g); thrust-limit comparisons flip sign (`_thr_sp(2) >= -thr_min` reads
`thr_up <= thr_min`). The attitude law is frame-free given q (body -> world) in the same convention; its yaw blend
turns about body z (FRD down in PX4, FLU up here) in both the reduction and recombination, so the weight has the
same meaning; the yaw-rate feed-forward is R^T e3 * yaw_rate with the ENU yaw rate (counter-clockwise from above).
The rate loop is axis-wise: roll and yaw FLU = roll and -yaw FRD, pitch FLU = -pitch FRD, applied consistently to
rates, setpoints and torques, so gains are unchanged.

Normalised thrust and torque are PX4's actuator controls as `sitl_plant.vehicle.mixer` mixes them: linearly into outputs
out_i (v1 = t + p + y, v2 = t - r - y, v3 = t - p + y, v4 = t + r - y), rotor speed u_i = u_max out_i (PX4 SITL's
motor model), so thrust ~ out^2 and the hover thrust is sqrt(m g / (4 K_T u_max^2)) (os4 0.75, luukkonen 0.62).
Linearised at hover output o_h, a roll control r gives tau_phi = 4 o_h l K_T u_max^2 r: MC_ROLLRATE_P = 0.15 thus
means 0.15 x 1.95 N m per rad/s on set A (os4, I_xx 7.5e-3): Kp / I_xx = 39 s^-1, the D term (0.003 x 1.95 N m s)
adding 78 % apparent inertia, a rate bandwidth near 22 rad/s; set B (luukkonen): 0.15 x 1.66 N m, 51 s^-1, D
103 %, about 25 rad/s. Both close well inside the 50 rad/s pole of the 20 ms motor lag and above the attitude
loop's 6.5 rad/s, so PX4's defaults are used as they are (tests/test_px4_control.py checks the step response;
docs/baselines.md has the numbers). The position loop's thrust law (linear in the normalised thrust around MPC_THR_HOVER) is PX4's with
THR_MDL_FAC = 0, as PX4 SITL runs it: the square law near hover doubles the effective vertical gain, and the
velocity integrator absorbs the curvature.

Gravity is the vehicle file's g (PX4 uses CONSTANTS_ONE_G = 9.80665), so that the nominal hover thrust holds the
nominal vehicle exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.rotations import (quat_conjugate, quat_from_rotmat, quat_multiply, quat_to_rotmat,
                                         yaw_from_quat)


# --- gains (PX4 parameter names, lower case; defaults of PX4 v1.13's *_params.c) ---------------------------------
@dataclass(frozen=True)
class PositionGains:
    """mc_pos_control_params.c. Velocity gains are in the "ACC" form: m/s^2 per m/s (P), per m (I), per m/s^2 (D)."""

    mpc_xy_p: float = 0.95          # horizontal position P [1/s]
    mpc_z_p: float = 1.0            # vertical position P [1/s]
    mpc_xy_vel_p_acc: float = 1.8   # [1/s]
    mpc_xy_vel_i_acc: float = 0.4   # [1/s^2]
    mpc_xy_vel_d_acc: float = 0.2   # [-]
    mpc_z_vel_p_acc: float = 4.0    # [1/s]
    mpc_z_vel_i_acc: float = 2.0    # [1/s^2]
    mpc_z_vel_d_acc: float = 0.0    # [-]
    mpc_xy_vel_max: float = 12.0    # horizontal velocity setpoint limit [m/s]
    mpc_z_vel_max_up: float = 3.0   # [m/s]
    mpc_z_vel_max_dn: float = 1.5   # [m/s]
    mpc_tiltmax_air: float = 45.0   # tilt limit [deg]
    mpc_thr_min: float = 0.12       # collective thrust limits [normalised]
    mpc_thr_max: float = 1.0
    mpc_thr_xy_marg: float = 0.3    # horizontal thrust kept when vertical has priority [normalised]


@dataclass(frozen=True)
class AttitudeGains:
    """mc_att_control_params.c. MC_ROLL_P = MC_PITCH_P = 6.5 in v1.13 (a later .yaml has 4.0 with a reference
    model, control-law.md section 5)."""

    mc_roll_p: float = 6.5          # [1/s]: rad/s per rad
    mc_pitch_p: float = 6.5
    mc_yaw_p: float = 2.8
    mc_yaw_weight: float = 0.4      # [0, 1]
    mc_rollrate_max: float = 220.0  # [deg/s]
    mc_pitchrate_max: float = 220.0
    mc_yawrate_max: float = 200.0


@dataclass(frozen=True)
class RateGains:
    """mc_rate_control_params.c; PX4's "ideal form": P, I, D are multiplied by K, FF is not. Outputs are normalised
    torques (module docstring)."""

    mc_rollrate_p: float = 0.15     # [1/(rad/s)]
    mc_rollrate_i: float = 0.2      # [1/rad]
    mc_rollrate_d: float = 0.003    # [1/(rad/s^2)]
    mc_rollrate_ff: float = 0.0
    mc_rollrate_k: float = 1.0
    mc_rr_int_lim: float = 0.30     # integrator limit [normalised torque]
    mc_pitchrate_p: float = 0.15
    mc_pitchrate_i: float = 0.2
    mc_pitchrate_d: float = 0.003
    mc_pitchrate_ff: float = 0.0
    mc_pitchrate_k: float = 1.0
    mc_pr_int_lim: float = 0.30
    mc_yawrate_p: float = 0.2
    mc_yawrate_i: float = 0.1
    mc_yawrate_d: float = 0.0
    mc_yawrate_ff: float = 0.0
    mc_yawrate_k: float = 1.0
    mc_yr_int_lim: float = 0.30


class Px4ControlError(ValueError):
    """A gain or a batch size is wrong; one line naming the field."""


def _check_gains(gains) -> None:
    for f in fields(gains):
        value = getattr(gains, f.name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
            raise Px4ControlError(f"{type(gains).__name__}: {f.name}: must be a finite number >= 0, got {value!r}")


# Packed gain layouts for the kernels.
_G_POS_P, _G_VEL_P, _G_VEL_I, _G_VEL_D = 0, 3, 6, 9    # 3 each (x, y, z)
_G_VXY_MAX, _G_VZ_UP, _G_VZ_DN, _G_TILT, _G_THR_MIN, _G_THR_MAX, _G_THR_XY_MARG = 12, 13, 14, 15, 16, 17, 18
_G_POS_DIM = 19
_G_ATT_P, _G_ATT_RATE_MAX, _G_ATT_YAW_W = 0, 3, 6
_G_ATT_DIM = 7
_G_RATE_P, _G_RATE_I, _G_RATE_D, _G_RATE_FF, _G_RATE_INT_LIM = 0, 3, 6, 9, 12
_G_RATE_DIM = 15


def pack_position_gains(g: PositionGains) -> np.ndarray:
    _check_gains(g)
    if g.mpc_xy_vel_p_acc <= 0.0:
        raise Px4ControlError("PositionGains: mpc_xy_vel_p_acc: must be > 0 (the anti-windup gain is 2 / it)")
    if not 0.0 < g.mpc_tiltmax_air < 90.0:
        raise Px4ControlError(f"PositionGains: mpc_tiltmax_air: must be in (0, 90) deg, got {g.mpc_tiltmax_air}")
    if not 0.0 <= g.mpc_thr_min < g.mpc_thr_max <= 1.0:
        raise Px4ControlError("PositionGains: mpc_thr_min, mpc_thr_max: need 0 <= min < max <= 1")
    a = np.empty(_G_POS_DIM)
    a[_G_POS_P:_G_POS_P + 3] = g.mpc_xy_p, g.mpc_xy_p, g.mpc_z_p
    a[_G_VEL_P:_G_VEL_P + 3] = g.mpc_xy_vel_p_acc, g.mpc_xy_vel_p_acc, g.mpc_z_vel_p_acc
    a[_G_VEL_I:_G_VEL_I + 3] = g.mpc_xy_vel_i_acc, g.mpc_xy_vel_i_acc, g.mpc_z_vel_i_acc
    a[_G_VEL_D:_G_VEL_D + 3] = g.mpc_xy_vel_d_acc, g.mpc_xy_vel_d_acc, g.mpc_z_vel_d_acc
    a[_G_VXY_MAX], a[_G_VZ_UP], a[_G_VZ_DN] = g.mpc_xy_vel_max, g.mpc_z_vel_max_up, g.mpc_z_vel_max_dn
    a[_G_TILT] = math.radians(g.mpc_tiltmax_air)
    # PositionControl::setThrustLimits keeps a minimum thrust so that the attitude can be inferred.
    a[_G_THR_MIN], a[_G_THR_MAX] = max(g.mpc_thr_min, 10e-4), g.mpc_thr_max
    a[_G_THR_XY_MARG] = g.mpc_thr_xy_marg
    return a


def pack_attitude_gains(g: AttitudeGains) -> np.ndarray:
    _check_gains(g)
    if g.mc_yaw_weight > 1.0:
        raise Px4ControlError(f"AttitudeGains: mc_yaw_weight: must be in [0, 1], got {g.mc_yaw_weight}")
    a = np.empty(_G_ATT_DIM)
    a[_G_ATT_P:_G_ATT_P + 3] = g.mc_roll_p, g.mc_pitch_p, g.mc_yaw_p
    # AttitudeControl::setProportionalGain compensates the yaw weight's rescaling of the yaw output.
    if g.mc_yaw_weight > 1e-4:
        a[_G_ATT_P + 2] /= g.mc_yaw_weight
    a[_G_ATT_RATE_MAX:_G_ATT_RATE_MAX + 3] = np.radians([g.mc_rollrate_max, g.mc_pitchrate_max, g.mc_yawrate_max])
    a[_G_ATT_YAW_W] = g.mc_yaw_weight
    return a


def pack_rate_gains(g: RateGains) -> np.ndarray:
    _check_gains(g)
    k = np.array([g.mc_rollrate_k, g.mc_pitchrate_k, g.mc_yawrate_k])
    a = np.empty(_G_RATE_DIM)
    a[_G_RATE_P:_G_RATE_P + 3] = k * [g.mc_rollrate_p, g.mc_pitchrate_p, g.mc_yawrate_p]
    a[_G_RATE_I:_G_RATE_I + 3] = k * [g.mc_rollrate_i, g.mc_pitchrate_i, g.mc_yawrate_i]
    a[_G_RATE_D:_G_RATE_D + 3] = k * [g.mc_rollrate_d, g.mc_pitchrate_d, g.mc_yawrate_d]
    a[_G_RATE_FF:_G_RATE_FF + 3] = g.mc_rollrate_ff, g.mc_pitchrate_ff, g.mc_yawrate_ff
    a[_G_RATE_INT_LIM:_G_RATE_INT_LIM + 3] = g.mc_rr_int_lim, g.mc_pr_int_lim, g.mc_yr_int_lim
    return a


def hover_thrust_normalised(params: VehicleParams) -> float:
    """Collective thrust that holds the vehicle (PX4's MPC_THR_HOVER) from these params: the output whose rotor
    speed u_max out gives m g, sqrt(m g / (4 K_T u_max^2)) (`sitl_plant.vehicle.mixer`, PX4 SITL output semantics)."""
    return math.sqrt(params.weight_n / params.max_thrust_n)


# --- small geometry (njit; explicit loops, since numba's `@` needs scipy's BLAS) ---------------------------------
@njit(cache=True)
def _dot3(a: np.ndarray, b: np.ndarray) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """ControlMath::addIfNotNan: NaN setpoint takes the addition; a NaN addition changes nothing."""
    if math.isnan(setpoint):
        return addition
    if math.isnan(addition):
        return setpoint
    return setpoint + addition


@njit(cache=True)
def _constrain_xy(v0x, v0y, v1x, v1y, vmax):
    """ControlMath::constrainXY: |v0 + v1| <= vmax, keeping as much of v0 (the position part) as possible."""
    sx, sy = v0x + v1x, v0y + v1y
    n0 = math.hypot(v0x, v0y)
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    if math.hypot(v1x - v0x, v1y - v0y) < 0.001:
        return v0x / n0 * vmax, v0y / n0 * vmax
    n1 = math.hypot(v1x, v1y)
    if n0 < 0.001:
        return v1x / n1 * vmax, v1y / n1 * vmax
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s


@njit(cache=True)
def _limit_tilt(z: np.ndarray, max_angle: float) -> None:
    """ControlMath::limitTilt against world up, in place on the unit vector z."""
    dot = min(max(z[2], -1.0), 1.0)
    angle = min(math.acos(dot), max_angle)
    rx, ry = z[0], z[1]             # rejection of z from e3
    rn = math.hypot(rx, ry)
    if rn * rn < 1.1920929e-07:     # FLT_EPSILON: exactly vertical
        rx, ry, rn = 1.0, 0.0, 1.0
    z[0] = math.sin(angle) * rx / rn
    z[1] = math.sin(angle) * ry / rn
    z[2] = math.cos(angle)


@njit(cache=True)
def attitude_from_thrust_dir(z_in: np.ndarray, yaw: float, q_out: np.ndarray) -> None:
    """ControlMath::bodyzToAttitude in ENU/FLU: body z along z_in, body x the heading `yaw` projected; q_out (4,)."""
    z = z_in.copy()
    n = math.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2])
    if n * n < 1.1920929e-07:
        z[0], z[1], z[2], n = 0.0, 0.0, 1.0, 1.0
    z /= n
    yc0, yc1 = -math.sin(yaw), math.cos(yaw)      # desired yaw direction rotated by pi/2 (body y of heading)
    x = np.array([yc1 * z[2], -yc0 * z[2], yc0 * z[1] - yc1 * z[0]])   # y_C x z
    if z[2] < 0.0:
        x = -x                                    # keep the nose forward when inverted
    if abs(z[2]) < 1e-6:
        x[0], x[1], x[2] = 0.0, 0.0, -1.0         # thrust in the horizontal plane (FRD's "x downside")
    x /= math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    r = np.empty((3, 3))
    y = (z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0])
    for k in range(3):
        r[k, 0], r[k, 1], r[k, 2] = x[k], y[k], z[k]
    q = quat_from_rotmat(r)
    for k in range(4):
        q_out[k] = q[k]


@njit(cache=True)
def _quat_between(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion rotating src onto dst (matrix::Quaternion(src, dst), eps 1e-5)."""
    cr = np.array([src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2],
                   src[0] * dst[1] - src[1] * dst[0]])
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    q = np.empty(4)
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dt < 0.0:
        a = np.abs(src)
        axis = np.zeros(3)
        if a[0] < a[1]:
            axis[0 if a[0] < a[2] else 2] = 1.0
        else:
            axis[1 if a[1] < a[2] else 2] = 1.0
        cr = np.array([src[1] * axis[2] - src[2] * axis[1], src[2] * axis[0] - src[0] * axis[2],
                       src[0] * axis[1] - src[1] * axis[0]])
        q[0] = 0.0
    else:
        q[0] = dt + math.sqrt(_dot3(src, src) * _dot3(dst, dst))
    q[1], q[2], q[3] = cr[0], cr[1], cr[2]
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


# --- per-vehicle laws (njit; composable into other kernels) ------------------------------------------------------
@njit(cache=True)
def position_step(g, hover, gravity, p, v, a_meas, p_sp, v_ff, a_ff, yaw_sp, yaw_now, vel_int, dt,
                  thr_out, q_out, v_sp_out, a_sp_out) -> None:
    """PositionControl::update for one vehicle, ENU. NaN entries of p_sp, v_ff, a_ff mean "not set".

    vel_int (3,) is updated in place [m/s^2]. Outputs: thr_out (3,) normalised thrust vector (ENU), q_out (4,)
    attitude setpoint, v_sp_out, a_sp_out (3,) the velocity and acceleration setpoints used.
    """
    # _positionControl: P position plus velocity feed-forward.
    v_pos = np.empty(3)
    for i in range(3):
        v_pos[i] = g[_G_POS_P + i] * (p_sp[i] - p[i])
        v_sp_out[i] = _add_if_not_nan(v_ff[i], v_pos[i])
        if math.isnan(v_pos[i]):
            v_pos[i] = 0.0
    v_sp_out[0], v_sp_out[1] = _constrain_xy(v_pos[0], v_pos[1], v_sp_out[0] - v_pos[0], v_sp_out[1] - v_pos[1],
                                             g[_G_VXY_MAX])
    v_sp_out[2] = min(max(v_sp_out[2], -g[_G_VZ_DN]), g[_G_VZ_UP])
    # _velocityControl: PID with D on the measured acceleration, added to the acceleration feed-forward.
    e_v = np.empty(3)
    for i in range(3):
        e_v[i] = v_sp_out[i] - v[i]
        acc_v = g[_G_VEL_P + i] * e_v[i] + vel_int[i] - g[_G_VEL_D + i] * a_meas[i]
        a_sp_out[i] = _add_if_not_nan(a_ff[i], acc_v)
        if math.isnan(a_sp_out[i]):
            a_sp_out[i] = 0.0   # nothing set on this axis; PositionControl::_inputValid rejects such setpoints
    # _accelerationControl: body z along (a_x, a_y, g), thrust scaled by the hover thrust.
    z = np.array([a_sp_out[0], a_sp_out[1], gravity])
    z /= math.sqrt(_dot3(z, z))
    _limit_tilt(z, g[_G_TILT])
    collective = (a_sp_out[2] * hover / gravity + hover) / z[2]
    collective = max(collective, g[_G_THR_MIN])
    for i in range(3):
        thr_out[i] = z[i] * collective
    thr_min, thr_max = g[_G_THR_MIN], g[_G_THR_MAX]
    # Vertical anti-windup: stop integrating into a saturated thrust.
    if (thr_out[2] <= thr_min and e_v[2] <= 0.0) or (thr_out[2] >= thr_max and e_v[2] >= 0.0):
        e_v[2] = 0.0
    # Vertical priority with a horizontal margin.
    xy = math.hypot(thr_out[0], thr_out[1])
    z_max_sq = thr_max * thr_max - min(xy, g[_G_THR_XY_MARG]) ** 2
    thr_out[2] = min(thr_out[2], math.sqrt(max(z_max_sq, 0.0)))
    xy_max_sq = thr_max * thr_max - thr_out[2] * thr_out[2]
    xy_max = math.sqrt(xy_max_sq) if xy_max_sq > 0.0 else 0.0
    if xy > xy_max:
        thr_out[0] *= xy_max / xy
        thr_out[1] *= xy_max / xy
    # Horizontal tracking anti-windup (Rundqwist 1990), as PositionControl.cpp.
    prod_x, prod_y = thr_out[0] * gravity / hover, thr_out[1] * gravity / hover
    arw = 2.0 / g[_G_VEL_P]
    if a_sp_out[0] ** 2 + a_sp_out[1] ** 2 > prod_x ** 2 + prod_y ** 2:
        e_v[0] -= arw * (a_sp_out[0] - prod_x)
        e_v[1] -= arw * (a_sp_out[1] - prod_y)
    for i in range(3):
        if math.isnan(e_v[i]):
            e_v[i] = 0.0
        vel_int[i] += e_v[i] * g[_G_VEL_I + i] * dt
    vel_int[2] = min(max(vel_int[2], -gravity), gravity)
    attitude_from_thrust_dir(thr_out, yaw_now if math.isnan(yaw_sp) else yaw_sp, q_out)


@njit(cache=True)
def attitude_step(g, q, q_sp, yaw_rate_ff, rates_out) -> None:
    """AttitudeControl::update (legacy, no reference model) for one vehicle; rates_out (3,) body FLU [rad/s].

    yaw_rate_ff: yaw rate about the world vertical [rad/s, ENU]; NaN for none.
    """
    r = quat_to_rotmat(q)
    r_sp = quat_to_rotmat(q_sp)
    qd_red = _quat_between(r[:, 2], r_sp[:, 2])
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_sp.copy()        # thrust exactly opposite: full attitude control already does the right thing
    else:
        qd_red = quat_multiply(qd_red, q)
    q_mix = quat_multiply(quat_conjugate(qd_red), q_sp)
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    w = min(max(q_mix[0], -1.0), 1.0)
    zc = min(max(q_mix[3], -1.0), 1.0)
    yw = g[_G_ATT_YAW_W]
    qd = quat_multiply(qd_red, np.array([math.cos(yw * math.acos(w)), 0.0, 0.0, math.sin(yw * math.asin(zc))]))
    qe = quat_multiply(quat_conjugate(q), qd)
    sign = 1.0 if qe[0] >= 0.0 else -1.0      # canonical: the short way round
    for i in range(3):
        rates_out[i] = 2.0 * sign * qe[i + 1] * g[_G_ATT_P + i]
    if not math.isnan(yaw_rate_ff):
        for i in range(3):
            rates_out[i] += r[2, i] * yaw_rate_ff    # world up expressed in body = third row of R
    for i in range(3):
        lim = g[_G_ATT_RATE_MAX + i]
        rates_out[i] = min(max(rates_out[i], -lim), lim)


@njit(cache=True)
def rate_step(g, omega, rates_sp, omega_dot, sat_pos, sat_neg, landed, rate_int, dt, torque_out) -> None:
    """RateControl::update for one vehicle: normalised torque (3,) FLU; rate_int (3,) updated in place."""
    for i in range(3):
        e = rates_sp[i] - omega[i]
        torque_out[i] = (g[_G_RATE_P + i] * e + rate_int[i] - g[_G_RATE_D + i] * omega_dot[i]
                         + g[_G_RATE_FF + i] * rates_sp[i])
        if landed:
            continue
        if sat_pos[i]:
            e = min(e, 0.0)
        if sat_neg[i]:
            e = max(e, 0.0)
        # PX4's i_factor: less integration for large rate errors (bounce-back after flips); 400 deg/s scale.
        f = e / math.radians(400.0)
        f = max(0.0, 1.0 - f * f)
        ri = rate_int[i] + f * g[_G_RATE_I + i] * e * dt
        if math.isfinite(ri):
            lim = g[_G_RATE_INT_LIM + i]
            rate_int[i] = min(max(ri, -lim), lim)


@njit(cache=True)
def axis_saturation(requested: np.ndarray, realised: np.ndarray, sat_pos: np.ndarray, sat_neg: np.ndarray) -> None:
    """Per-axis flags for the rate integrator from one vehicle's requested and realised normalised controls (4,)
    (roll, pitch, yaw, ...): positive when the mixer delivered less than asked, negative when more."""
    for i in range(3):
        tol = 1e-9 * max(1.0, abs(requested[i]))
        sat_pos[i] = realised[i] < requested[i] - tol
        sat_neg[i] = realised[i] > requested[i] + tol


# --- batch kernels -----------------------------------------------------------------------------------------------
@njit(cache=True)
def _position_batch(g, hover, gravity, p, v, a, p_sp, v_ff, a_ff, yaw_sp, yaw_now, vel_int, dt,
                    thr, q_sp, v_sp, a_sp):
    shared = hover.shape[0] == 1
    for i in range(p.shape[0]):
        j = 0 if shared else i
        position_step(g, hover[j], gravity[j], p[i], v[i], a[i], p_sp[i], v_ff[i], a_ff[i], yaw_sp[i], yaw_now[i],
                      vel_int[i], dt, thr[i], q_sp[i], v_sp[i], a_sp[i])


@njit(cache=True)
def _attitude_batch(g, q, q_sp, yaw_rate_ff, rates):
    for i in range(q.shape[0]):
        attitude_step(g, q[i], q_sp[i], yaw_rate_ff[i], rates[i])


@njit(cache=True)
def _rate_batch(g, omega, rates_sp, omega_dot, sat_pos, sat_neg, landed, rate_int, dt, torque):
    for i in range(omega.shape[0]):
        rate_step(g, omega[i], rates_sp[i], omega_dot[i], sat_pos[i], sat_neg[i], landed[i], rate_int[i], dt,
                  torque[i])


@njit(cache=True)
def _saturation_batch(requested, realised, sat_pos, sat_neg):
    for i in range(requested.shape[0]):
        axis_saturation(requested[i], realised[i], sat_pos[i], sat_neg[i])


def _rows(a, n: int, width: int, what: str) -> np.ndarray:
    """(width,) or (n, width) -> contiguous (n, width) float64."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape == (width,):
        arr = np.broadcast_to(arr, (n, width))
    if arr.shape != (n, width):
        raise Px4ControlError(f"{what}: expected shape ({width},) or ({n}, {width}), got {arr.shape}")
    return np.ascontiguousarray(arr)


def _column(a, n: int, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise Px4ControlError(f"{what}: expected a scalar or shape ({n},), got {arr.shape}")
    return np.ascontiguousarray(arr)


# --- the Python face ---------------------------------------------------------------------------------------------
class PositionLoop:
    """Position P + velocity PID + thrust vector and attitude setpoint for N vehicles (PositionControl.cpp).

    hover_thrust: normalised hover thrust, scalar or (N,) (see `hover_thrust_normalised`); gravity [m/s^2].
    State: `vel_int` (N, 3) [m/s^2] the velocity integrator. After `update`: `v_sp`, `a_sp` (N, 3) ENU.
    """

    def __init__(self, gains: PositionGains, hover_thrust, gravity_m_s2=9.81, n: int = 1):
        self.gains = gains
        self._g = pack_position_gains(gains)
        self.n = n
        self.hover_thrust = _column(hover_thrust, n, "hover_thrust")
        self.gravity = _column(gravity_m_s2, n, "gravity_m_s2")
        if np.any(self.hover_thrust <= 0.0) or np.any(self.hover_thrust >= 1.0):
            raise Px4ControlError(f"hover_thrust: must be in (0, 1), got {self.hover_thrust}")
        self.vel_int = np.zeros((n, 3))
        self.v_sp = np.zeros((n, 3))
        self.a_sp = np.zeros((n, 3))

    def reset(self) -> None:
        self.vel_int[:] = 0.0

    def update(self, dt: float, p_enu, v_enu, a_enu, q_enu_flu, p_sp_enu, v_sp_enu, a_sp_enu, yaw_sp):
        """One step of dt [s]. States (N, 3)/(N, 4); setpoints (3,) or (N, 3), yaw_sp [rad] scalar or (N,);
        NaN = not set (PX4). Returns (thrust_enu (N, 3) normalised vector, q_sp (N, 4), thrust (N,) = its norm)."""
        n = self.n
        q = _rows(q_enu_flu, n, 4, "q_enu_flu")
        thr, q_sp = np.empty((n, 3)), np.empty((n, 4))
        _position_batch(self._g, self.hover_thrust, self.gravity, _rows(p_enu, n, 3, "p_enu"),
                        _rows(v_enu, n, 3, "v_enu"), _rows(a_enu, n, 3, "a_enu"), _rows(p_sp_enu, n, 3, "p_sp_enu"),
                        _rows(v_sp_enu, n, 3, "v_sp_enu"), _rows(a_sp_enu, n, 3, "a_sp_enu"),
                        _column(yaw_sp, n, "yaw_sp"), yaw_from_quat(q), self.vel_int, float(dt),
                        thr, q_sp, self.v_sp, self.a_sp)
        return thr, q_sp, np.linalg.norm(thr, axis=1)


class AttitudeLoop:
    """Quaternion attitude P law (AttitudeControl.cpp, legacy form) for N vehicles; stateless, so no dt."""

    def __init__(self, gains: AttitudeGains, n: int = 1):
        self.gains = gains
        self._g = pack_attitude_gains(gains)
        self.n = n

    def update(self, q_enu_flu, q_sp_enu_flu, yaw_rate_ff=np.nan) -> np.ndarray:
        """(N, 4) attitude, (4,)/(N, 4) setpoint, yaw-rate feed-forward [rad/s ENU] (NaN: none) -> rates_sp (N, 3)."""
        n = self.n
        rates = np.empty((n, 3))
        _attitude_batch(self._g, _rows(q_enu_flu, n, 4, "q_enu_flu"), _rows(q_sp_enu_flu, n, 4, "q_sp_enu_flu"),
                        _column(yaw_rate_ff, n, "yaw_rate_ff"), rates)
        return rates


class RateLoop:
    """Body-rate PID (RateControl.cpp) for N vehicles; output normalised torque (N, 3) [roll, pitch, yaw].

    State: `rate_int` (N, 3) integrators [normalised torque]; `sat_pos`, `sat_neg` (N, 3) the allocation's
    per-axis saturation of the previous step (set them with `set_saturation` after mixing).
    """

    def __init__(self, gains: RateGains, n: int = 1):
        self.gains = gains
        self._g = pack_rate_gains(gains)
        self.n = n
        self.rate_int = np.zeros((n, 3))
        self.sat_pos = np.zeros((n, 3), dtype=np.bool_)
        self.sat_neg = np.zeros((n, 3), dtype=np.bool_)

    def reset(self) -> None:
        self.rate_int[:] = 0.0
        self.sat_pos[:] = False
        self.sat_neg[:] = False

    def update(self, dt: float, omega_flu, rates_sp_flu, omega_dot_flu, landed=None) -> np.ndarray:
        """One step of dt [s]: body rates, setpoint, measured angular acceleration (N, 3) -> torque (N, 3) normalised.
        landed (N,) bool freezes the integrators (PX4 does not integrate on the ground)."""
        n = self.n
        torque = np.empty((n, 3))
        landed_arr = np.zeros(n, dtype=np.bool_) if landed is None else np.asarray(landed, dtype=np.bool_)
        _rate_batch(self._g, _rows(omega_flu, n, 3, "omega_flu"), _rows(rates_sp_flu, n, 3, "rates_sp_flu"),
                    _rows(omega_dot_flu, n, 3, "omega_dot_flu"), self.sat_pos, self.sat_neg, landed_arr,
                    self.rate_int, float(dt), torque)
        return torque

    def set_saturation(self, requested_controls, realised_controls) -> None:
        """From the normalised controls (N, 4) sent to the mixer and those it realised (`Mixer.realised_normalised`)."""
        n = self.n
        _saturation_batch(_rows(requested_controls, n, 4, "requested_controls"),
                          _rows(realised_controls, n, 4, "realised_controls"), self.sat_pos, self.sat_neg)
