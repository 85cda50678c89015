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

No numba kernel of its own (no `loop_kernel`): the in-process loop runs `update()` in Python, numpy-vectorised
over the batch. Gains: offboard/controllers/gains/indi.toml, table [indi]. Units and frames as in
`offboard.controllers.base`: world ENU, body FLU, SI units.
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
from sitl_plant.vehicle.rotations import quats_from_rotmats, rotmats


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


class _Lpf2:
    """H(s) = w^2 / (s^2 + 2 zeta w s + w^2) on (N, k) arrays, semi-implicit Euler; `x` the output, `xd` its
    derivative. The same discretisation filters the gyro and the actuator model (the matching INDI needs)."""

    def __init__(self, omega_rad_s: float, zeta: float = math.sqrt(0.5)) -> None:
        self.w2, self.c = omega_rad_s ** 2, 2.0 * zeta * omega_rad_s
        self.x = self.xd = np.zeros((0, 3))

    def reset(self, x0: np.ndarray) -> None:
        self.x, self.xd = np.array(x0, dtype=np.float64), np.zeros_like(x0, dtype=np.float64)

    def step(self, u: np.ndarray, dt: float) -> None:
        self.xd = self.xd + dt * (self.w2 * (u - self.x) - self.c * self.xd)
        self.x = self.x + dt * self.xd


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(np.einsum("ni,ni->n", v, v))[:, None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (N, 3) arrays (np.cross costs several times more at these sizes)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


class Indi(Controller):
    """INDI position and attitude control (module docstring) with the nominal m, J, motor lag and mixer."""

    name = "indi"

    def __init__(self, params: VehicleParams, gains: IndiGains | None = None, n: int = 1) -> None:
        self.params = params
        self.gains = gains if gains is not None else IndiGains()
        self.mixer = Mixer(params)
        self._m, self._g = params.mass_kg, params.gravity_m_s2
        self._j = np.array(params.inertia_kg_m2, dtype=np.float64)
        self._tau_m = params.motor_time_constant_s
        self._cos_tilt = math.cos(math.radians(self.gains.tilt_max_deg))
        self._delay = int(self.gains.model_delay_steps)
        self._torque_applied = True
        self.reset(n, 0.0, None, None)

    def reset(self, n: int, t: float, est: Estimate | None, ref: Reference | None) -> None:
        w = 2.0 * math.pi * self.gains.filter_hz
        self.n, self._t_prev = n, float(t)
        self._held = np.zeros(n, dtype=bool)
        self._gyro, self._acc, self._tau, self._thr = _Lpf2(w), _Lpf2(w), _Lpf2(w), _Lpf2(w)
        omega = np.zeros((n, 3)) if est is None else est.omega_flu
        acc = np.zeros((n, 3)) if est is None else est.a_enu
        self._gyro.reset(omega)
        self._acc.reset(acc)
        # The motors are assumed to make the specific force the accelerometer feels (hover if level and still).
        spec = acc + np.array([0.0, 0.0, self._g])
        thrust = self._m * np.linalg.norm(spec, axis=1)
        u0, _ = self.mixer.motor_speeds(thrust, np.zeros((n, 3)))
        self._u_model = u0
        self._u_queue = [u0.copy() for _ in range(self._delay + 1)]   # commands not yet seen by the model
        thr0, tau0 = self.mixer.wrench(u0)
        self._tau.reset(tau0)
        r = np.broadcast_to(np.eye(3), (n, 3, 3)) if est is None else rotmats(est.q_enu_flu)
        self._thr.reset(thr0[:, None] / self._m * r[:, :, 2])
        self._sig: dict[str, np.ndarray] = {k: np.zeros((n, 3)) for k in
                                            ("e_x", "a_ref", "a_f", "t_c", "alpha_ref", "omega_dot_f", "tau_f")}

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
        g, m, j = self.gains, self._m, self._j
        dt, self._t_prev = max(float(t) - self._t_prev, 0.0), float(t)
        r = rotmats(est.q_enu_flu)
        b3 = r[:, :, 2]
        # Actuator model (first-order motor lag on the commands, delayed as the measurements are), then H(s).
        if dt > 0.0:
            self._u_model = self._u_model + (1.0 - math.exp(-dt / self._tau_m)) * (self._u_queue[0] - self._u_model)
        thr_model, tau_model = self.mixer.wrench(self._u_model)
        self._tau.step(tau_model, dt)
        self._thr.step(thr_model[:, None] / m * b3, dt)
        self._gyro.step(est.omega_flu, dt)
        self._acc.step(est.a_enu, dt)
        # Outer loop: acceleration-level INDI (Tal and Karaman).
        e_x = est.p_enu - ref.p_enu
        a_ref = ref.a_enu - g.kx * e_x - g.kv * (est.v_enu - ref.v_enu)
        gravity = np.array([0.0, 0.0, self._g])
        t_c = np.where(self._held[:, None], gravity + a_ref, self._thr.x + a_ref - self._acc.x)
        t_c[:, 2] = np.maximum(t_c[:, 2], 0.1 * self._g)
        h = np.hypot(t_c[:, 0], t_c[:, 1])
        h_max = t_c[:, 2] * math.sqrt(1.0 - self._cos_tilt ** 2) / self._cos_tilt
        t_c[:, :2] *= np.minimum(1.0, h_max / np.maximum(h, 1e-12))[:, None]
        thrust = np.maximum(m * np.einsum("ni,ni->n", t_c, b3), 0.0)
        # Desired attitude from the thrust direction and the reference yaw, its rate from the jerk.
        b3d = _unit(t_c)
        b1c = np.array([math.cos(ref.yaw), math.sin(ref.yaw), 0.0])
        b2d = _unit(_cross(b3d, np.broadcast_to(b1c, b3d.shape)))
        b1d = _cross(b2d, b3d)
        rd = np.empty((self.n, 3, 3))
        rd[:, :, 0], rd[:, :, 1], rd[:, :, 2] = b1d, b2d, b3d
        b3d_dot = (ref.jerk_enu - b3d * (b3d @ ref.jerk_enu)[:, None]) / np.sqrt(np.einsum("ni,ni->n", t_c, t_c))[:, None]
        w_ff = np.empty((self.n, 3))
        w_ff[:, 0] = -np.einsum("ni,ni->n", b2d, b3d_dot)
        w_ff[:, 1] = np.einsum("ni,ni->n", b1d, b3d_dot)
        w_ff[:, 2] = ref.yaw_rate * b3d[:, 2]
        rtrd = np.einsum("nji,njk->nik", r, rd)                     # R^T R_d
        skew = np.einsum("nji,njk->nik", rd, r) - rtrd              # R_d^T R - R^T R_d
        e_r = 0.5 * skew[:, (2, 0, 1), (1, 2, 0)]
        rates_sp = np.einsum("nij,nj->ni", rtrd, w_ff) - g.k_att * e_r
        # Inner loop: angular-acceleration INDI (Smeur, Chu and de Croon).
        alpha_ref = g.k_rate * (rates_sp - est.omega_flu)
        # On the rates path the vehicle's rate loop makes the torque: no increment on a torque never applied (it
        # would wind up against the model), just the torque of alpha_ref for the mix of the thrust.
        torque = self._tau.x + j * (alpha_ref - self._gyro.xd) if self._torque_applied else j * alpha_ref
        u, sat = self.mixer.motor_speeds(thrust, torque)
        self._u_queue.append(u)
        self._u_queue.pop(0)
        self._sig = {"e_x": e_x, "a_ref": a_ref, "a_f": self._acc.x, "t_c": t_c, "alpha_ref": alpha_ref,
                     "omega_dot_f": self._gyro.xd, "tau_f": self._tau.x}
        return Command(thrust_n=thrust, torque_flu_nm=torque, motor_speed_cmd_rad_s=u, saturated=sat,
                       q_sp_enu_flu=quats_from_rotmats(rd), rates_sp_flu=rates_sp)

    def signals(self) -> dict[str, np.ndarray]:
        """e_x [m]; a_ref, a_f, t_c [m/s^2] world ENU; alpha_ref, omega_dot_f [rad/s^2], tau_f [N m] body FLU."""
        return {k: v.copy() for k, v in self._sig.items()}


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
