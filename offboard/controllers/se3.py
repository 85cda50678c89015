"""Geometric tracking control on SE(3): T. Lee, M. Leok, N. H. McClamroch, CDC 2010 (control-law.md section 5.4).

Lee et al. use a z-down world; here world ENU (z up), body FLU, so gravity and thrust change sign:

  e_x = x - x_d,  e_v = v - v_d
  F   = -k_x e_x - k_v e_v + m g e3 + m a_d            (desired force, z up)
  f   = F . R e3                                       (collective thrust [N], floored at 0)
  b3d = F / |F|,  b1d = (cos psi_d, sin psi_d, 0),  b2d = unit(b3d x b1d),  R_d = [b2d x b3d, b2d, b3d]
  e_R = 1/2 vee(R_d^T R - R^T R_d),  e_Omega = Omega - R^T R_d Omega_d
  M   = -k_R e_R - k_Omega e_Omega + Omega x J Omega - J (hat(Omega) R^T R_d Omega_d - R^T R_d Omega_dot_d)

Gains keep Lee's bandwidths rather than his numbers (his vehicle: m = 4.34 kg, J = diag(0.082, 0.0845, 0.1377)):
k_x = 16 m and k_v = 5.6 m (omega_n = 4 rad/s, zeta = 0.7 per unit mass), k_R = 107.4 J and k_Omega = 31.0 J per
axis (Lee's 8.81 / 0.082 and 2.54 / 0.082), with the NOMINAL m and J. The TOML file stores the per-unit gains.
A tilt limit on b3d (not in Lee et al.; off the helix's 17 deg) keeps a large position error from flipping it.

Omega_d, Omega_dot_d are those of R_d(t) itself (Lee et al.'s Omega_c, Omega_dot_c), by differential flatness
from the reference's jerk and snap plus the measured acceleration a (`Estimate.a_enu`) for the feedback part:

  F_dot  = -k_x e_v - k_v (a - a_d) + m jerk_d
  F_ddot = -k_x (a - a_d) + m snap_d            (the -k_v (jerk - jerk_d) term would need the vehicle's jerk)

and psi_d, psi_dot_d, psi_ddot_d. For a unit vector b = c / |c|:

  b_dot  = (c_dot - b (b . c_dot)) / |c|
  b_ddot = (c_ddot - b (b . c_ddot) - b (b_dot . c_dot) - 2 b_dot (b . c_dot)) / |c|

applied to b3d (c = F) and b2d (c = b3d x b1d, c_dot = b3d_dot x b1d + b3d x b1d_dot, c_ddot = b3d_ddot x b1d
+ 2 b3d_dot x b1d_dot + b3d x b1d_ddot); b1 = b2 x b3 likewise. Then hat(Omega_d) = R_d^T R_d_dot and
Omega_dot_d = vee(skew(R_d^T R_d_ddot)) (R^T R_ddot = hat(Omega)^2 + hat(Omega_dot), the square symmetric).
With zero tracking error this is the exact flat attitude trajectory. Why the feedback part matters: with
Omega_d from the reference alone, the attitude loop answers a commanded tilt through K_R / (s^2 + K_Omega s + K_R)
= 107 / ((s + 4)(s + 27)), a 4 rad/s lag under a 4 rad/s position loop: the linearised lateral cascade
s^4 + 31 s^3 + 107.4 s^2 + 601 s + 1718 fails Hurwitz (a1 a2 a3 = 2.00e6 < a3^2 + a1^2 a4 = 2.01e6) and from a
level hover start on the helix it settled into a 10-15 cm limit cycle (11 cm RMS, 5-30 s). Differentiating the
feedback puts K_Omega s + K_R in the numerator: the attitude follows at about 27 rad/s (0.4 mm RMS).

Rate path: `rates_sp` = R^T R_d Omega_d - (k_R / k_Omega) o e_R, the body-rate setpoint for which a rate loop
-k_Omega (Omega - rates_sp) reproduces Lee's feedback -k_R e_R - k_Omega e_Omega.

`Se3I` adds integral action (geometric PID, after Goodarzi, Lee, Lee, ECC 2013), since what SE(3) loses under
parameter uncertainty is a steady error a constant thrust or weight mismatch leaves without an integrator:

  e_i = int e_x dt, e_I = int e_R dt, each clamped so that |k_i e_i| <= integral_acc_max [m/s^2 per unit mass]
  and |k_I e_I| <= integral_ang_acc_max [rad/s^2 per unit inertia] (anti-windup)
  F  += -k_i e_i       (and F_dot += -k_i e_x, F_ddot += -k_i e_v for the flat Omega_d, Omega_dot_d)
  M  += -k_I e_I,   rates_sp += -(k_I / k_Omega) e_I

Per axis the loops are then m s^3 + k_v s^2 + k_x s + k_i and J s^3 + k_Omega s^2 + k_R s + k_I, stable iff
k_v k_x > m k_i and k_Omega k_R > J k_I (Routh): the gain file is refused otherwise. The integrators are held at
zero while the vehicle rests on the ground (`set_ground_hold`). With k_i = k_I = 0 it is `Se3` to the bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, LoopKernel, Reference
from offboard.controllers.gain_io import check_sections, numbers_from_table, read_gain_file
from offboard.controllers.gains import GainsError
from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.mixer import Mixer, mix_one, speed_from_s
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.rotations import quat_from_rotmat, quat_to_rotmat


@dataclass(frozen=True)
class Se3Gains:
    """Per-unit gains of Lee et al. 2010 (module docstring); absolute gains = these x nominal m or J_ii."""

    kx_per_kg: float = 16.0              # k_x / m [1/s^2]
    kv_per_kg: float = 5.6               # k_v / m [1/s]
    kr_per_inertia: float = 107.4        # k_R / J_ii [1/s^2]
    komega_per_inertia: float = 31.0     # k_Omega / J_ii [1/s]
    tilt_max_deg: float = 60.0           # largest angle of b3d from world z [deg]

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Se3Gains":
        check_sections(data, source, ("se3",))
        gains = numbers_from_table(cls, data.get("se3", {}), source, "se3")
        for name in ("kx_per_kg", "kv_per_kg", "kr_per_inertia", "komega_per_inertia"):
            if getattr(gains, name) == 0.0:
                raise GainsError(f"{source}: se3.{name}: must be > 0")
        if not 0.0 < gains.tilt_max_deg < 90.0:
            raise GainsError(f"{source}: se3.tilt_max_deg: must be in (0, 90), got {gains.tilt_max_deg!r}")
        return gains

    @classmethod
    def load(cls, path_or_name: str | Path = "se3") -> "Se3Gains":
        data, source = read_gain_file(path_or_name)
        return cls.from_dict(data, source)


@dataclass(frozen=True)
class Se3IGains(Se3Gains):
    """`Se3Gains` plus the integral gains of `Se3I` (module docstring); absolute = these x nominal m or J_ii."""

    ki_per_kg: float = 16.0                    # k_i / m [1/s^3]: lateral poles -1.9 +- 2.4j, -1.7 with k_x, k_v
    kI_per_inertia: float = 100.0              # k_I / J_ii [1/s^3]
    integral_acc_max_m_s2: float = 3.0         # clamp on k_i e_i / m [m/s^2]
    integral_ang_acc_max_rad_s2: float = 20.0  # clamp on k_I e_I / J_ii [rad/s^2]

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Se3IGains":
        gains = super().from_dict(data, source)
        if not gains.kv_per_kg * gains.kx_per_kg > gains.ki_per_kg:
            raise GainsError(f"{source}: se3.ki_per_kg: must be < kx_per_kg kv_per_kg = "
                             f"{gains.kx_per_kg * gains.kv_per_kg:g} (Routh), got {gains.ki_per_kg:g}")
        if not gains.komega_per_inertia * gains.kr_per_inertia > gains.kI_per_inertia:
            raise GainsError(f"{source}: se3.kI_per_inertia: must be < kr_per_inertia komega_per_inertia = "
                             f"{gains.kr_per_inertia * gains.komega_per_inertia:g} (Routh), got "
                             f"{gains.kI_per_inertia:g}")
        return gains

    @classmethod
    def load(cls, path_or_name: str | Path = "se3i") -> "Se3IGains":
        data, source = read_gain_file(path_or_name)
        return cls.from_dict(data, source)


# Packed constants: k_x, k_v [N/m, N s/m]; k_R (3), k_Omega (3); J (3); m, g; cos(tilt_max); mixer s_min, u_max,
# thrust scale, torque scales (3); Se3I: k_i [N/(m s)], k_I (3), clamps on k_i e_i [N] and k_I e_I (3) [N m].
C_KX, C_KV, C_KR, C_KW, C_J, C_M, C_G, C_COS_TILT = 0, 1, 2, 5, 8, 11, 12, 13
C_SMIN, C_UMAX, C_TSCALE, C_QSCALE = 14, 15, 16, 17
C_KI, C_KIR, C_ILIM, C_ILIMR = 20, 21, 24, 25
C_DIM = 28
# Output columns per vehicle.
O_EX, O_EV, O_ER, O_EW, O_WD, O_WD_DOT, O_F, O_THRUST, O_TORQUE = 0, 3, 6, 9, 12, 15, 18, 21, 22
O_U, O_SAT, O_QSP, O_RSP = 25, 29, 30, 34
O_DIM = 37


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _unit_derivs(c, cd, cdd):
    """b = c / |c| and its first two time derivatives (module docstring)."""
    n = math.sqrt(_dot(c, c))
    b = c / n
    bd = (cd - b * _dot(b, cd)) / n
    bdd = (cdd - b * _dot(b, cdd) - b * _dot(bd, cd) - 2.0 * bd * _dot(b, cd)) / n
    return b, bd, bdd


@njit(cache=True)
def _matT_mat(a, b):
    """a^T b for 3x3."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
    return out


@njit(cache=True)
def _mat_vec(a, v):
    return np.array([a[0, 0] * v[0] + a[0, 1] * v[1] + a[0, 2] * v[2],
                     a[1, 0] * v[0] + a[1, 1] * v[1] + a[1, 2] * v[2],
                     a[2, 0] * v[0] + a[2, 1] * v[1] + a[2, 2] * v[2]])


@njit(cache=True)
def _vee_skew(a):
    """vee of the skew-symmetric part of a 3x3."""
    return np.array([0.5 * (a[2, 1] - a[1, 2]), 0.5 * (a[0, 2] - a[2, 0]), 0.5 * (a[1, 0] - a[0, 1])])


@njit(cache=True)
def desired_attitude(force, force_d, force_dd, yaw, yaw_rate, yaw_acc):
    """R_d, Omega_d, Omega_dot_d from the desired force (3,) and its two derivatives, and psi_d with two derivatives."""
    b3, b3d, b3dd = _unit_derivs(force, force_d, force_dd)
    cy, sy = math.cos(yaw), math.sin(yaw)
    b1c = np.array([cy, sy, 0.0])
    b1c_d = yaw_rate * np.array([-sy, cy, 0.0])
    b1c_dd = yaw_acc * np.array([-sy, cy, 0.0]) - yaw_rate * yaw_rate * b1c
    c = _cross(b3, b1c)
    c_d = _cross(b3d, b1c) + _cross(b3, b1c_d)
    c_dd = _cross(b3dd, b1c) + 2.0 * _cross(b3d, b1c_d) + _cross(b3, b1c_dd)
    b2, b2d, b2dd = _unit_derivs(c, c_d, c_dd)
    b1 = _cross(b2, b3)
    b1d = _cross(b2d, b3) + _cross(b2, b3d)
    b1dd = _cross(b2dd, b3) + 2.0 * _cross(b2d, b3d) + _cross(b2, b3dd)
    rd, rd_d, rd_dd = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for k in range(3):
        rd[k, 0], rd[k, 1], rd[k, 2] = b1[k], b2[k], b3[k]
        rd_d[k, 0], rd_d[k, 1], rd_d[k, 2] = b1d[k], b2d[k], b3d[k]
        rd_dd[k, 0], rd_dd[k, 1], rd_dd[k, 2] = b1dd[k], b2dd[k], b3dd[k]
    return rd, _vee_skew(_matT_mat(rd, rd_d)), _vee_skew(_matT_mat(rd, rd_dd))


@njit(cache=True)
def _tilt_limit(f, cos_max):
    """Scale the horizontal part of f so that its angle from world z is at most acos(cos_max); f_z kept > 0."""
    out = f.copy()
    fz = max(f[2], 1e-6)
    out[2] = fz
    h = math.hypot(f[0], f[1])
    h_max = fz * math.sqrt(1.0 - cos_max * cos_max) / cos_max
    if h > h_max:
        out[0] *= h_max / h
        out[1] *= h_max / h
    return out


@njit(cache=True)
def _integrate(x, rate, dt, gain, limit):
    """x += dt rate, then clamped so that |gain x| <= limit (anti-windup); gain 0 leaves x at 0."""
    if gain == 0.0:
        return 0.0
    bound = limit / gain
    return min(max(x + dt * rate, -bound), bound)


@njit(cache=True)
def _se3_kernel(c, p, v, a, q, omega, ref_p, ref_v, ref_a, ref_j, ref_s, yaw, yaw_rate, yaw_acc, out, integ, dt,
                held):
    """One step for every vehicle; `integ` (N, 6) holds e_i, e_I of Se3I (zeros and k_i = k_I = 0 for Se3)."""
    m = c[C_M]
    s = np.empty(4)
    for i in range(p.shape[0]):
        o = out[i]
        r = quat_to_rotmat(q[i])
        ex, ev = p[i] - ref_p, v[i] - ref_v
        for k in range(3):
            integ[i, k] = 0.0 if held[i] else _integrate(integ[i, k], ex[k], dt, c[C_KI], c[C_ILIM])
        force = -c[C_KX] * ex - c[C_KV] * ev + m * ref_a - c[C_KI] * integ[i, 0:3]
        force[2] += m * c[C_G]
        f = max(force[0] * r[0, 2] + force[1] * r[1, 2] + force[2] * r[2, 2], 0.0)
        ea = a[i] - ref_a
        force_d = -c[C_KX] * ev - c[C_KV] * ea + m * ref_j - c[C_KI] * ex
        force_dd = -c[C_KX] * ea + m * ref_s - c[C_KI] * ev
        rd, wd, wd_dot = desired_attitude(_tilt_limit(force, c[C_COS_TILT]), force_d, force_dd,
                                          yaw, yaw_rate, yaw_acc)
        rtrd = _matT_mat(r, rd)
        er = _vee_skew(_matT_mat(rd, r))           # 1/2 vee(R_d^T R - R^T R_d)
        wd_body = _mat_vec(rtrd, wd)               # R^T R_d Omega_d
        wd_dot_body = _mat_vec(rtrd, wd_dot)
        w = omega[i]
        ew = w - wd_body
        jw = np.array([c[C_J] * w[0], c[C_J + 1] * w[1], c[C_J + 2] * w[2]])
        gyro = _cross(w, jw)
        cor = _cross(w, wd_body) - wd_dot_body     # hat(Omega) R^T R_d Omega_d - R^T R_d Omega_dot_d
        for k in range(3):
            ei = 0.0 if held[i] else _integrate(integ[i, 3 + k], er[k], dt, c[C_KIR + k], c[C_ILIMR + k])
            integ[i, 3 + k] = ei
            o[O_TORQUE + k] = (-c[C_KR + k] * er[k] - c[C_KW + k] * ew[k] + gyro[k] - c[C_J + k] * cor[k]
                               - c[C_KIR + k] * ei)
            o[O_RSP + k] = wd_body[k] - c[C_KR + k] / c[C_KW + k] * er[k] - c[C_KIR + k] / c[C_KW + k] * ei
            o[O_EX + k], o[O_EV + k], o[O_ER + k], o[O_EW + k] = ex[k], ev[k], er[k], ew[k]
            o[O_WD + k], o[O_WD_DOT + k], o[O_F + k] = wd[k], wd_dot[k], force[k]
        o[O_THRUST] = f
        sat = mix_one(o[O_TORQUE] / c[C_QSCALE], o[O_TORQUE + 1] / c[C_QSCALE + 1], o[O_TORQUE + 2] / c[C_QSCALE + 2],
                      f / c[C_TSCALE], c[C_SMIN], s)
        for k in range(4):
            o[O_U + k] = speed_from_s(s[k], c[C_UMAX])
        o[O_SAT] = 1.0 if sat else 0.0
        q_sp = quat_from_rotmat(rd)
        for k in range(4):                     # element by element: a slice copy compiles numba's shape-error text
            o[O_QSP + k] = q_sp[k]


# signals()'s keys in order with (base of the raw row part: outputs 0, integrators O_DIM; first column), width 3
_SIGNAL_COLUMNS = (("e_x", 0, O_EX), ("e_v", 0, O_EV), ("e_R", 0, O_ER), ("e_Omega", 0, O_EW), ("Omega_d", 0, O_WD),
                   ("Omega_dot_d", 0, O_WD_DOT), ("F_des", 0, O_F), ("e_i", O_DIM, 0), ("e_I", O_DIM, 3))


class Se3(Controller):
    """Lee-Leok-McClamroch geometric controller with nominal m, J and mixer; stateless apart from its outputs."""

    name = "se3"
    _signal_columns = _SIGNAL_COLUMNS[:7]          # Se3I adds its integrators

    def __init__(self, params: VehicleParams, gains: Se3Gains | None = None, n: int = 1):
        self.params = params
        self.gains = gains if gains is not None else Se3Gains()
        self.mixer = Mixer(params)
        g, j, m = self.gains, np.array(params.inertia_kg_m2), params.mass_kg
        self._c = np.zeros(C_DIM)
        self._c[C_KX], self._c[C_KV] = g.kx_per_kg * m, g.kv_per_kg * m
        self._c[C_KR:C_KR + 3] = g.kr_per_inertia * j
        self._c[C_KW:C_KW + 3] = g.komega_per_inertia * j
        self._c[C_J:C_J + 3] = j
        self._c[C_M], self._c[C_G] = m, params.gravity_m_s2
        self._c[C_COS_TILT] = math.cos(math.radians(g.tilt_max_deg))
        self._c[C_SMIN], self._c[C_UMAX] = self.mixer.s_min[0], self.mixer.u_max[0]
        self._c[C_TSCALE] = self.mixer.thrust_scale_n[0]
        self._c[C_QSCALE:C_QSCALE + 3] = self.mixer.torque_scale_nm[0]
        self.reset(n, 0.0, None, None)

    def reset(self, n: int, t: float, est: Estimate | None, ref: Reference | None) -> None:
        self.n = n
        self.out = np.zeros((n, O_DIM))
        self.integral = np.zeros((n, 6))          # Se3I's e_i [m s], e_I [s]; zero for Se3
        self._held = np.zeros(n, dtype=np.bool_)
        self._t_prev = float(t)

    def update(self, t: float, est: Estimate, ref: Reference) -> Command:
        if est.n != self.n:
            raise ValueError(f"{self.name}: built for {self.n} vehicles, estimate has {est.n} (call reset)")
        dt, self._t_prev = max(float(t) - self._t_prev, 0.0), float(t)
        _se3_kernel(self._c, est.p_enu, est.v_enu, est.a_enu, est.q_enu_flu, est.omega_flu, ref.p_enu, ref.v_enu,
                    ref.a_enu, ref.jerk_enu, ref.snap_enu, ref.yaw, ref.yaw_rate, ref.yaw_acc, self.out,
                    self.integral, dt, self._held)
        o = self.out
        return Command(thrust_n=o[:, O_THRUST].copy(), torque_flu_nm=o[:, O_TORQUE:O_TORQUE + 3].copy(),
                       motor_speed_cmd_rad_s=o[:, O_U:O_U + 4].copy(), saturated=o[:, O_SAT] != 0.0,
                       q_sp_enu_flu=o[:, O_QSP:O_QSP + 4].copy(), rates_sp_flu=o[:, O_RSP:O_RSP + 3].copy())

    def loop_kernel(self) -> LoopKernel:
        """`_se3_kernel` with the live arrays: integrators (N, 6) as the state, outputs (N, O_DIM), the packed
        gains and nominal values (C_DIM,); only Se3I holds its integrators on the ground."""
        return LoopKernel("se3", self.integral, self.out, self._c, self._held, type(self).set_ground_hold
                          is not Se3.set_ground_hold, (O_THRUST, O_TORQUE, O_U, O_SAT, O_QSP, O_RSP))

    def set_time(self, t: float) -> None:
        self._t_prev = float(t)

    def signal_layout(self) -> tuple[int, dict[str, tuple[int, int, bool]]]:
        """The raw row is the outputs (O_DIM) then the integrators (6); signals()'s keys -> their columns."""
        return O_DIM + 6, {name: (base + c, base + c + 3, False) for name, base, c in self._signal_columns}

    def signal_row(self, row: np.ndarray) -> None:
        row[:O_DIM] = self.out[0]
        row[O_DIM:] = self.integral[0]

    def signals(self) -> dict[str, np.ndarray]:
        o = self.out
        return {"e_x": o[:, O_EX:O_EX + 3].copy(),              # position error [m]
                "e_v": o[:, O_EV:O_EV + 3].copy(),              # velocity error [m/s]
                "e_R": o[:, O_ER:O_ER + 3].copy(),              # attitude error [-]
                "e_Omega": o[:, O_EW:O_EW + 3].copy(),          # rate error [rad/s]
                "Omega_d": o[:, O_WD:O_WD + 3].copy(),          # desired rates in the desired frame [rad/s]
                "Omega_dot_d": o[:, O_WD_DOT:O_WD_DOT + 3].copy(),
                "F_des": o[:, O_F:O_F + 3].copy()}              # desired force, world ENU [N]


class Se3I(Se3):
    """`Se3` with integral action on e_x and e_R (geometric PID; module docstring), gains `Se3IGains`."""

    name = "se3i"
    _signal_columns = _SIGNAL_COLUMNS

    def __init__(self, params: VehicleParams, gains: Se3IGains | None = None, n: int = 1):
        g = gains if gains is not None else Se3IGains()
        super().__init__(params, g, n)
        j = np.array(params.inertia_kg_m2)
        self._c[C_KI], self._c[C_KIR:C_KIR + 3] = g.ki_per_kg * params.mass_kg, g.kI_per_inertia * j
        self._c[C_ILIM] = g.integral_acc_max_m_s2 * params.mass_kg
        self._c[C_ILIMR:C_ILIMR + 3] = g.integral_ang_acc_max_rad_s2 * j

    def set_ground_hold(self, on_ground: np.ndarray) -> None:
        """(N,) bool: vehicles resting on the ground keep both integrators at zero (they would only wind up
        against the ground, as PX4 resets its integrators while landed). Applies from the next update."""
        held = np.array(on_ground, dtype=np.bool_).reshape(-1)
        if held.shape[0] != self.n:
            raise ValueError(f"{self.name}: ground hold for {held.shape[0]} vehicles, controller has {self.n}")
        self._held = held

    def signals(self) -> dict[str, np.ndarray]:
        return {**super().signals(), "e_i": self.integral[:, 0:3].copy(),   # int e_x dt [m s]
                "e_I": self.integral[:, 3:6].copy()}                        # int e_R dt [s]
