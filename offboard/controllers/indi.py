"""INDI: incremental nonlinear dynamic inversion, built only on the public controller interface (docs/controllers.md).

Inner loop, after E. J. J. Smeur, Q. Chu, G. C. H. E. de Croon, "Adaptive incremental nonlinear dynamic inversion
for attitude control of micro air vehicles", JGCD 39(3), 2016: the body torque is the torque the motors make now
plus the increment that turns the measured angular acceleration into the one asked for,

  tau_c = tau_f + J (alpha_ref - Omega_dot_f)

where Omega_dot_f is the derivative of the gyro through a second-order low-pass H(s) = w^2 / (s^2 + 2 zeta w s + w^2)
and tau_f the torque of the modelled motor speeds (a first-order motor lag A(s) = 1 / (tau_m s + 1) of the speeds
commanded, tau_m the NOMINAL motor time constant) through the same H(s), so that both carry the same delay (Smeur's
"synchronisation" of the actuator and the sensor filter). Nothing of the vehicle's inertia or aerodynamics enters
but J (nominal) as the control effectiveness: the rest is measured.

Outer loop, after E. Tal, S. Karaman, "Accurate tracking of aggressive quadrotor trajectories using incremental
nonlinear dynamic inversion and differential flatness", IEEE TCST 29(3), 2021: the same increment at the level of
acceleration,

  a_ref = a_d + k_x (p_d - p) + k_v (v_d - v)                      (world ENU [m/s^2])
  t_c   = t_f + (a_ref - a_f)                                      (specific thrust vector [m/s^2], world ENU)

with a_f the measured acceleration (`Estimate.a_enu`, from the accelerometer) through H(s) and t_f the specific
thrust of the modelled motor speeds along the body z axis (T / m R e3) through H(s). The thrust direction gives
the desired attitude with the reference yaw (b3d = t_c / |t_c|, tilt-limited), the collective thrust is
m t_c . R e3; the attitude error e_R = 1/2 vee(R_d^T R - R^T R_d) and a body-rate reference

  Omega_ref = R^T R_d Omega_ff - k_att e_R,     alpha_ref = k_rate (Omega_ref - Omega)

where Omega_ff is the rotation rate of R_d from the reference jerk (b3d_dot = (j_d - b3d (b3d . j_d)) / |t_c|,
Tal and Karaman's jerk feed-forward) and the yaw rate.

Increments integrate: a vehicle resting on the ground (the ground reaction is not in the model) would wind t_c up
without bound, so while `set_ground_hold` says it rests the outer loop uses the model's own acceleration
(t_c = g e3 + a_ref, no increment), as the INDI implementations of Paparazzi and PX4 switch INDI off on the ground.
The actuator model is delayed by `model_delay_steps` control periods to match a measurement that arrives that
late (the realistic protocol's one period).

No `loop_kernel`, so the in-process loop calls `update()` from Python every step, as it calls any plugin's. The
arithmetic of a step is the plugin's own numba kernel over the batch (`_indi_law`, about 4x the numpy form it
replaced in a tuning trial; tests/test_indi.py holds it to that numpy form, kept there as the reference); the
actuator model's delay queue and the mixer stay in Python. Gains: offboard/controllers/gains/indi.toml, table
[indi]. Units and frames as in `offboard.controllers.base`: world ENU, body FLU, SI units.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, Reference
from offboard.controllers.gain_io import check_sections, numbers_from_table, read_gain_file
from offboard.controllers.gains import GainsError
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.rotations import quat_from_rotmat, quat_to_rotmat, rotmats


@dataclass(frozen=True)
class IndiGains:
    """The INDI gains (module docstring); per unit, so they carry over between vehicles."""

    kx: float = 16.0                 # position gain [1/s^2]
    kv: float = 6.0                  # velocity gain [1/s]
    k_att: float = 12.0              # attitude error -> body rate [1/s]
    k_rate: float = 40.0             # body-rate error -> angular acceleration [1/s]
    filter_hz: float = 10.0          # cut-off of the second-order filter H(s) [Hz] (Butterworth, zeta 0.707)
    tilt_max_deg: float = 45.0       # largest angle of b3d from world z [deg]
    model_delay_steps: float = 1.0   # control periods the actuator model is delayed (0, 1, 2, ...)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "IndiGains":
        check_sections(data, source, ("indi",))
        g = numbers_from_table(cls, data.get("indi", {}), source, "indi")
        for name in ("kx", "kv", "k_att", "k_rate", "filter_hz"):
            if getattr(g, name) == 0.0:
                raise GainsError(f"{source}: indi.{name}: must be > 0")
        if not 0.0 < g.tilt_max_deg < 90.0:
            raise GainsError(f"{source}: indi.tilt_max_deg: must be in (0, 90), got {g.tilt_max_deg!r}")
        if g.model_delay_steps != int(g.model_delay_steps) or g.model_delay_steps > 10:
            raise GainsError(f"{source}: indi.model_delay_steps: must be a whole number 0-10, got "
                             f"{g.model_delay_steps!r}")
        return g


# Filter rows of Indi's filter state (4, N, 3): the gyro, the accelerometer's acceleration, the modelled torque,
# the modelled specific thrust vector, each through H(s).
F_GYRO, F_ACC, F_TAU, F_THR = 0, 1, 2, 3
# Signal rows of `_indi_law`'s sig (7, N, 3), in `Indi.signals` order.
SIGNALS = ("e_x", "a_ref", "a_f", "t_c", "alpha_ref", "omega_dot_f", "tau_f")
S_EX, S_AREF, S_AF, S_TC, S_ALPHA, S_WDF, S_TAUF = range(7)
# `_indi_law`'s parameter vector.
G_KX, G_KV, G_KATT, G_KRATE, G_W2, G_C, G_COS_TILT, G_M, G_G, G_J = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
G_DIM = 12


@njit(cache=True)
def _lpf2_step(x, xd, u, w2, c, dt):
    """One step of H(s) = w^2 / (s^2 + 2 zeta w s + w^2) (c = 2 zeta w), semi-implicit Euler, in place on the
    output x (3,) and its derivative xd (3,): the same discretisation filters the gyro and the actuator model (the
    matching INDI needs)."""
    for k in range(3):
        xd[k] = xd[k] + dt * (w2 * (u[k] - x[k]) - c * xd[k])
        x[k] = x[k] + dt * xd[k]


@njit(cache=True)
def _indi_law(dt, gp, held, torque_applied, q, omega, acc, p, v, p_d, v_d, a_d, j_d, yaw_d, yaw_rate_d,
              thr_model, tau_model, fx, fxd, thrust, torque, rates_sp, q_sp, sig):
    """The law of the module docstring for N vehicles, from the filters' step to the body torque; Indi.update
    around it runs the actuator model and the mixer. fx, fxd (4, N, 3): the filters' outputs and derivatives
    (F_*), stepped in place; thrust (N,), torque (N, 3), rates_sp (N, 3), q_sp (N, 4), sig (7, N, 3) (S_*): out."""
    kx, kv, k_att, k_rate = gp[G_KX], gp[G_KV], gp[G_KATT], gp[G_KRATE]
    w2, c, cos_tilt, m, g = gp[G_W2], gp[G_C], gp[G_COS_TILT], gp[G_M], gp[G_G]
    b1c = np.array([math.cos(yaw_d), math.sin(yaw_d), 0.0])
    spec, t_c, b3d_dot, w_ff = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    rd, rtrd = np.empty((3, 3)), np.empty((3, 3))
    for i in range(q.shape[0]):
        r = quat_to_rotmat(q[i])
        # Actuator model through H(s) (the same delay as the measurements), then the measurements through H(s).
        _lpf2_step(fx[F_TAU, i], fxd[F_TAU, i], tau_model[i], w2, c, dt)
        for k in range(3):
            spec[k] = thr_model[i] / m * r[k, 2]
        _lpf2_step(fx[F_THR, i], fxd[F_THR, i], spec, w2, c, dt)
        _lpf2_step(fx[F_GYRO, i], fxd[F_GYRO, i], omega[i], w2, c, dt)
        _lpf2_step(fx[F_ACC, i], fxd[F_ACC, i], acc[i], w2, c, dt)
        # Outer loop: acceleration-level INDI (Tal and Karaman), tilt-limited.
        e_x, a_ref = sig[S_EX, i], sig[S_AREF, i]
        for k in range(3):
            e_x[k] = p[i, k] - p_d[k]
            a_ref[k] = a_d[k] - kx * e_x[k] - kv * (v[i, k] - v_d[k])
            t_c[k] = a_ref[k] if held[i] else fx[F_THR, i, k] + a_ref[k] - fx[F_ACC, i, k]
        if held[i]:
            t_c[2] += g
        t_c[2] = max(t_c[2], 0.1 * g)
        h = math.hypot(t_c[0], t_c[1])
        scale = min(1.0, t_c[2] * math.sqrt(1.0 - cos_tilt ** 2) / cos_tilt / max(h, 1e-12))
        t_c[0] *= scale
        t_c[1] *= scale
        thrust[i] = max(m * (t_c[0] * r[0, 2] + t_c[1] * r[1, 2] + t_c[2] * r[2, 2]), 0.0)
        # Desired attitude from the thrust direction and the reference yaw, its rate from the jerk.
        norm_tc = math.sqrt(t_c[0] * t_c[0] + t_c[1] * t_c[1] + t_c[2] * t_c[2])
        for k in range(3):
            rd[k, 2] = t_c[k] / norm_tc
        b3d = rd[:, 2]
        rd[0, 1] = b3d[1] * b1c[2] - b3d[2] * b1c[1]
        rd[1, 1] = b3d[2] * b1c[0] - b3d[0] * b1c[2]
        rd[2, 1] = b3d[0] * b1c[1] - b3d[1] * b1c[0]
        n2 = math.sqrt(rd[0, 1] * rd[0, 1] + rd[1, 1] * rd[1, 1] + rd[2, 1] * rd[2, 1])
        for k in range(3):
            rd[k, 1] /= n2
        rd[0, 0] = rd[1, 1] * rd[2, 2] - rd[2, 1] * rd[1, 2]
        rd[1, 0] = rd[2, 1] * rd[0, 2] - rd[0, 1] * rd[2, 2]
        rd[2, 0] = rd[0, 1] * rd[1, 2] - rd[1, 1] * rd[0, 2]
        b3_j = b3d[0] * j_d[0] + b3d[1] * j_d[1] + b3d[2] * j_d[2]
        for k in range(3):
            b3d_dot[k] = (j_d[k] - b3d[k] * b3_j) / norm_tc
        w_ff[0] = -(rd[0, 1] * b3d_dot[0] + rd[1, 1] * b3d_dot[1] + rd[2, 1] * b3d_dot[2])
        w_ff[1] = rd[0, 0] * b3d_dot[0] + rd[1, 0] * b3d_dot[1] + rd[2, 0] * b3d_dot[2]
        w_ff[2] = yaw_rate_d * b3d[2]
        # e_R = 1/2 vee(R_d^T R - R^T R_d), Omega_ref = R^T R_d Omega_ff - k_att e_R.
        for a in range(3):
            for b in range(3):
                rtrd[a, b] = r[0, a] * rd[0, b] + r[1, a] * rd[1, b] + r[2, a] * rd[2, b]
        e_r0 = 0.5 * (rtrd[1, 2] - rtrd[2, 1])
        e_r1 = 0.5 * (rtrd[2, 0] - rtrd[0, 2])
        e_r2 = 0.5 * (rtrd[0, 1] - rtrd[1, 0])
        for k in range(3):
            rates_sp[i, k] = rtrd[k, 0] * w_ff[0] + rtrd[k, 1] * w_ff[1] + rtrd[k, 2] * w_ff[2]
        rates_sp[i, 0] -= k_att * e_r0
        rates_sp[i, 1] -= k_att * e_r1
        rates_sp[i, 2] -= k_att * e_r2
        # Inner loop: angular-acceleration INDI (Smeur, Chu and de Croon). On the rates path the vehicle's rate
        # loop makes the torque: no increment on a torque never applied (it would wind up against the model), just
        # the torque of alpha_ref for the mix of the thrust.
        for k in range(3):
            alpha = k_rate * (rates_sp[i, k] - omega[i, k])
            sig[S_ALPHA, i, k] = alpha
            if torque_applied:
                torque[i, k] = fx[F_TAU, i, k] + gp[G_J + k] * (alpha - fxd[F_GYRO, i, k])
            else:
                torque[i, k] = gp[G_J + k] * alpha
            sig[S_AF, i, k], sig[S_TC, i, k] = fx[F_ACC, i, k], t_c[k]
            sig[S_WDF, i, k], sig[S_TAUF, i, k] = fxd[F_GYRO, i, k], fx[F_TAU, i, k]
        q_sp[i] = quat_from_rotmat(rd)


class Indi(Controller):
    """INDI position and attitude control (module docstring) with the nominal m, J, motor lag and mixer."""

    name = "indi"

    def __init__(self, params: VehicleParams, gains: IndiGains | None = None, n: int = 1) -> None:
        self.params = params
        self.gains = gains if gains is not None else IndiGains()
        self.mixer = Mixer(params)
        self._m, self._g = params.mass_kg, params.gravity_m_s2
        self._tau_m = params.motor_time_constant_s
        self._delay = int(self.gains.model_delay_steps)
        w, zeta = 2.0 * math.pi * self.gains.filter_hz, math.sqrt(0.5)
        gp = np.zeros(G_DIM)
        gp[[G_KX, G_KV, G_KATT, G_KRATE]] = self.gains.kx, self.gains.kv, self.gains.k_att, self.gains.k_rate
        gp[[G_W2, G_C, G_COS_TILT]] = w ** 2, 2.0 * zeta * w, math.cos(math.radians(self.gains.tilt_max_deg))
        gp[[G_M, G_G]] = self._m, self._g
        gp[G_J:G_J + 3] = params.inertia_kg_m2
        self._gp = gp
        self._torque_applied = True
        self.reset(n, 0.0, None, None)

    def reset(self, n: int, t: float, est: Estimate | None, ref: Reference | None) -> None:
        self.n, self._t_prev = n, float(t)
        self._held = np.zeros(n, dtype=bool)
        omega = np.zeros((n, 3)) if est is None else est.omega_flu
        acc = np.zeros((n, 3)) if est is None else est.a_enu
        # The motors are assumed to make the specific force the accelerometer feels (hover if level and still).
        spec = acc + np.array([0.0, 0.0, self._g])
        thrust = self._m * np.linalg.norm(spec, axis=1)
        u0, _ = self.mixer.motor_speeds(thrust, np.zeros((n, 3)))
        self._u_model = u0
        self._u_queue = [u0.copy() for _ in range(self._delay + 1)]   # commands not yet seen by the model
        thr0, tau0 = self.mixer.wrench(u0)
        r = np.broadcast_to(np.eye(3), (n, 3, 3)) if est is None else rotmats(est.q_enu_flu)
        self._fx, self._fxd = np.zeros((4, n, 3)), np.zeros((4, n, 3))     # every filter at rest on its input
        self._fx[F_GYRO], self._fx[F_ACC], self._fx[F_TAU] = omega, acc, tau0
        self._fx[F_THR] = thr0[:, None] / self._m * r[:, :, 2]
        self._sig = np.zeros((len(SIGNALS), n, 3))

    def set_torque_applied(self, applied: bool) -> None:
        """False on the body-rate path (`rates_sp` is flown by the vehicle's rate loop): the inner increment off."""
        self._torque_applied = bool(applied)

    def set_ground_hold(self, on_ground: np.ndarray) -> None:
        """(N,) bool: resting vehicles fly the outer loop on the model, without increments (module docstring)."""
        held = np.array(on_ground, dtype=bool).reshape(-1)
        if held.shape[0] != self.n:
            raise ValueError(f"indi: ground hold for {held.shape[0]} vehicles, controller has {self.n}")
        self._held = held

    def update(self, t: float, est: Estimate, ref: Reference) -> Command:
        if est.n != self.n:
            raise ValueError(f"indi: built for {self.n} vehicles, estimate has {est.n} (call reset)")
        dt, self._t_prev = max(float(t) - self._t_prev, 0.0), float(t)
        # Actuator model: a first-order motor lag on the commands, delayed as the measurements are.
        if dt > 0.0:
            self._u_model = self._u_model + (1.0 - math.exp(-dt / self._tau_m)) * (self._u_queue[0] - self._u_model)
        thr_model, tau_model = self.mixer.wrench(self._u_model)
        n = self.n
        thrust, torque, rates_sp, q_sp = np.empty(n), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 4))
        f64 = np.float64
        _indi_law(dt, self._gp, self._held, self._torque_applied, est.q_enu_flu.astype(f64, copy=False),
                  est.omega_flu.astype(f64, copy=False), est.a_enu.astype(f64, copy=False),
                  est.p_enu.astype(f64, copy=False), est.v_enu.astype(f64, copy=False),
                  np.asarray(ref.p_enu, f64), np.asarray(ref.v_enu, f64), np.asarray(ref.a_enu, f64),
                  np.asarray(ref.jerk_enu, f64), float(ref.yaw), float(ref.yaw_rate), thr_model, tau_model,
                  self._fx, self._fxd, thrust, torque, rates_sp, q_sp, self._sig)
        u, sat = self.mixer.motor_speeds(thrust, torque)
        self._u_queue.append(u)
        self._u_queue.pop(0)
        return Command(thrust_n=thrust, torque_flu_nm=torque, motor_speed_cmd_rad_s=u, saturated=sat,
                       q_sp_enu_flu=q_sp, rates_sp_flu=rates_sp)

    def signals(self) -> dict[str, np.ndarray]:
        """e_x [m]; a_ref, a_f, t_c [m/s^2] world ENU; alpha_ref, omega_dot_f [rad/s^2], tau_f [N m] body FLU."""
        return {name: self._sig[k].copy() for k, name in enumerate(SIGNALS)}


def make_indi(nominal: VehicleParams, gains: str | Path | None = None, **overrides: object) -> Indi:
    """The registry's factory: `Indi` with the gain file (default the shipped indi.toml) and overrides by name."""
    g = IndiGains.from_dict(*read_gain_file("indi" if gains is None else gains))
    if overrides:
        g = IndiGains.from_dict({"indi": {**dataclasses.asdict(g), **overrides}}, "<override>")
    return Indi(nominal, g)


def _tuning_space():
    from offboard.controllers.registry import TuningParam, TuningSpace
    # Per-unit gains around the shipped ones: position and velocity a factor 4 either side, the attitude and rate
    # loops and the filter cut-off within what the 20 ms motor lag and the 2 ms period leave (rate loop below
    # ~1 / (2 tau_m) = 25 rad/s is too slow, above ~120 it meets the filter's phase).
    return TuningSpace((TuningParam("kx", 4.0, 64.0, True), TuningParam("kv", 1.5, 24.0, True),
                        TuningParam("k_att", 4.0, 40.0, True), TuningParam("k_rate", 15.0, 120.0, True),
                        TuningParam("filter_hz", 4.0, 30.0, True)), table="indi")


make_indi.tuning_space = _tuning_space()
