"""The PX4 cascade as an offboard baseline: `sitl_plant.vehicle.px4_control`'s loops, run with NOMINAL parameters.

Per update: position P + velocity PID (reference position, velocity and acceleration as PX4 setpoints: the full
offboard "position + velocity + acceleration" combination), thrust vector and attitude setpoint with psi_d and
its rate as yaw feed-forward, quaternion attitude P, body-rate PID with D on `Estimate.omega_dot_flu`, then the
nominal mixer in PX4's output space (`sitl_plant.vehicle.mixer`): out_i from the normalised controls by geometry and
desaturation, motor speeds u_max out_i (PX4 SITL's motor model), so the nominal hover thrust
sqrt(m g / (4 K_T u_max^2)) gives m g. The command's thrust_n and torque_flu_nm are the nominal wrench of those
motor speeds (K_T u_i^2 through the paper's matrix), so `Mixer.normalise` of them gives back the same outputs.
The rate integrator's anti-windup uses the per-axis saturation of the previous step's allocation, as PX4 does
with its control allocator's flags. Every step is one numba kernel over the batch.

Gains: offboard/controllers/gains/px4.toml, tables [position], [attitude], [rate] with PX4's parameter names (lower case);
a missing key keeps PX4's v1.13 default.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, Reference
from offboard.controllers.gain_io import check_sections, numbers_from_table, read_gain_file
from offboard.controllers.gains import GainsError
from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.mixer import Mixer, mix_one, realised_one
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.px4_control import (AttitudeGains, PositionGains, Px4ControlError, RateGains, attitude_step,
                                            axis_saturation, hover_thrust_normalised, pack_attitude_gains,
                                            pack_position_gains, pack_rate_gains, position_step, rate_step)

_SECTIONS = ("position", "attitude", "rate")


@dataclass(frozen=True)
class Px4CascadeGains:
    position: PositionGains = field(default_factory=PositionGains)
    attitude: AttitudeGains = field(default_factory=AttitudeGains)
    rate: RateGains = field(default_factory=RateGains)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Px4CascadeGains":
        check_sections(data, source, _SECTIONS)
        gains = cls(position=numbers_from_table(PositionGains, data.get("position", {}), source, "position"),
                    attitude=numbers_from_table(AttitudeGains, data.get("attitude", {}), source, "attitude"),
                    rate=numbers_from_table(RateGains, data.get("rate", {}), source, "rate"))
        try:
            pack_position_gains(gains.position)
            pack_attitude_gains(gains.attitude)
            pack_rate_gains(gains.rate)
        except Px4ControlError as exc:
            raise GainsError(f"{source}: {exc}") from None
        return gains

    @classmethod
    def load(cls, path_or_name: str | Path = "px4") -> "Px4CascadeGains":
        data, source = read_gain_file(path_or_name)
        return cls.from_dict(data, source)


# State columns per vehicle.
S_VEL_INT, S_RATE_INT, S_SAT_POS, S_SAT_NEG = 0, 3, 6, 9
S_DIM = 12
# Output columns per vehicle.
O_THR_VEC, O_QSP, O_RSP, O_TQ_NORM, O_THRUST, O_TORQUE, O_U, O_SAT, O_VSP, O_ASP = 0, 3, 7, 10, 13, 14, 17, 21, 22, 25
O_DIM = 28
# Nominal-vehicle vector: hover thrust, g, the mixer's physical thrust scale and 3 torque scales (4 K_T u_max^2,
# 2 l K_T u_max^2, 2 l K_T u_max^2, 4 K_D u_max^2), lowest PX4 output out_min, u_max.
N_HOVER, N_G, N_TSCALE, N_QSCALE, N_OMIN, N_UMAX = 0, 1, 2, 3, 6, 7
N_DIM = 8


@njit(cache=True)
def _cascade_kernel(gp, ga, gr, nom, p, v, a, q, omega, omega_dot, ref_p, ref_v, ref_a, yaw, yaw_rate, dt,
                    held, state, out):
    thr, q_sp, rates = np.empty(3), np.empty(4), np.empty(3)
    tq, outp, controls, realised = np.empty(3), np.empty(4), np.empty(4), np.empty(4)   # outp: PX4 outputs
    s, phys = np.empty(4), np.empty(4)
    v_sp, a_sp = np.empty(3), np.empty(3)
    sat_pos, sat_neg = np.empty(3, dtype=np.bool_), np.empty(3, dtype=np.bool_)
    for i in range(p.shape[0]):
        st, o = state[i], out[i]
        vel_int, rate_int = st[S_VEL_INT:S_VEL_INT + 3], st[S_RATE_INT:S_RATE_INT + 3]
        if held[i]:
            # On the ground (PX4 MulticopterPositionControl before and during the take-off ramp): no horizontal
            # correction accumulates; the vertical integrator runs, so thrust builds until the vehicle lifts off.
            vel_int[0], vel_int[1] = 0.0, 0.0
        position_step(gp, nom[N_HOVER], nom[N_G], p[i], v[i], a[i], ref_p, ref_v, ref_a, yaw, yaw, vel_int, dt,
                      thr, q_sp, v_sp, a_sp)
        attitude_step(ga, q[i], q_sp, yaw_rate, rates)
        for k in range(3):
            sat_pos[k] = st[S_SAT_POS + k] != 0.0
            sat_neg[k] = st[S_SAT_NEG + k] != 0.0
        # PX4 mc_rate_control: the rate integrator is frozen while (maybe) landed.
        rate_step(gr, omega[i], rates, omega_dot[i], sat_pos, sat_neg, held[i], rate_int, dt, tq)
        thrust_norm = math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
        controls[0], controls[1], controls[2], controls[3] = tq[0], tq[1], tq[2], thrust_norm
        sat = mix_one(tq[0], tq[1], tq[2], thrust_norm, nom[N_OMIN], outp)
        realised_one(outp, realised)
        axis_saturation(controls, realised, sat_pos, sat_neg)
        for k in range(4):
            s[k] = outp[k] * outp[k]          # u_i^2 / u_max^2
        realised_one(s, phys)               # the wrench in the physical scales
        for k in range(3):
            st[S_SAT_POS + k] = 1.0 if sat_pos[k] else 0.0
            st[S_SAT_NEG + k] = 1.0 if sat_neg[k] else 0.0
            o[O_THR_VEC + k], o[O_RSP + k], o[O_TQ_NORM + k] = thr[k], rates[k], tq[k]
            o[O_TORQUE + k] = phys[k] * nom[N_QSCALE + k]
            o[O_VSP + k], o[O_ASP + k] = v_sp[k], a_sp[k]
        for k in range(4):
            o[O_QSP + k] = q_sp[k]
            o[O_U + k] = nom[N_UMAX] * outp[k]
        o[O_THRUST] = phys[3] * nom[N_TSCALE]
        o[O_SAT] = 1.0 if sat else 0.0


class Px4Cascade(Controller):
    """PX4 v1.13 multicopter cascade (position -> attitude -> rates -> mixer) with nominal parameters."""

    name = "px4"

    def __init__(self, params: VehicleParams, gains: Px4CascadeGains | None = None, n: int = 1):
        self.params = params
        self.gains = gains if gains is not None else Px4CascadeGains()
        self.mixer = Mixer(params)
        self._gp = pack_position_gains(self.gains.position)
        self._ga = pack_attitude_gains(self.gains.attitude)
        self._gr = pack_rate_gains(self.gains.rate)
        self._nom = np.zeros(N_DIM)
        self._nom[N_HOVER] = hover_thrust_normalised(params)
        self._nom[N_G] = params.gravity_m_s2
        self._nom[N_TSCALE] = self.mixer.thrust_scale_n[0]
        self._nom[N_QSCALE:N_QSCALE + 3] = self.mixer.torque_scale_nm[0]
        self._nom[N_OMIN], self._nom[N_UMAX] = self.mixer.out_min[0], self.mixer.u_max[0]
        self._alloc(n)
        self._t_prev = 0.0

    def _alloc(self, n: int) -> None:
        self.n = n
        self.state = np.zeros((n, S_DIM))   # velocity and rate integrators, allocation saturation flags
        self.out = np.zeros((n, O_DIM))     # last command and internal setpoints
        self.held = np.zeros(n, dtype=np.bool_)   # (N,) on the ground (set_ground_hold)

    def reset(self, n: int, t: float, est: Estimate, ref: Reference) -> None:
        """Integrators zero (the nominal hover thrust is the vertical feed-forward), no saturation."""
        self._alloc(n)
        self._t_prev = t

    def update(self, t: float, est: Estimate, ref: Reference) -> Command:
        if est.n != self.n:
            raise ValueError(f"px4: built for {self.n} vehicles, estimate has {est.n} (call reset)")
        dt = t - self._t_prev
        self._t_prev = t
        _cascade_kernel(self._gp, self._ga, self._gr, self._nom, est.p_enu, est.v_enu, est.a_enu, est.q_enu_flu,
                        est.omega_flu, est.omega_dot_flu, ref.p_enu, ref.v_enu, ref.a_enu, ref.yaw, ref.yaw_rate,
                        dt, self.held, self.state, self.out)
        o = self.out
        return Command(thrust_n=o[:, O_THRUST].copy(), torque_flu_nm=o[:, O_TORQUE:O_TORQUE + 3].copy(),
                       motor_speed_cmd_rad_s=o[:, O_U:O_U + 4].copy(), saturated=o[:, O_SAT] != 0.0,
                       q_sp_enu_flu=o[:, O_QSP:O_QSP + 4].copy(), rates_sp_flu=o[:, O_RSP:O_RSP + 3].copy())

    def set_ground_hold(self, on_ground: np.ndarray) -> None:
        """(N,) bool: vehicles resting on the ground, PX4's landed handling from the next update on: the rate
        integrator frozen (mc_rate_control while landed), the horizontal velocity integrator at zero (mc_pos_control
        resets its integrators until the take-off ramp), the vertical one integrating so that a vehicle weaker than
        nominal still builds the thrust to lift off (as PX4's ramp-up does)."""
        held = np.array(on_ground, dtype=np.bool_).reshape(-1)
        if held.shape[0] != self.n:
            raise ValueError(f"px4: ground hold for {held.shape[0]} vehicles, controller has {self.n} (reset first)")
        self.held = held

    def signals(self) -> dict[str, np.ndarray]:
        o, s = self.out, self.state
        return {"vel_int": s[:, S_VEL_INT:S_VEL_INT + 3].copy(),       # [m/s^2] velocity integrator
                "rate_int": s[:, S_RATE_INT:S_RATE_INT + 3].copy(),    # [normalised torque]
                "v_sp": o[:, O_VSP:O_VSP + 3].copy(),                  # velocity setpoint [m/s]
                "a_sp": o[:, O_ASP:O_ASP + 3].copy(),                  # acceleration setpoint [m/s^2]
                "thrust_vec_norm": o[:, O_THR_VEC:O_THR_VEC + 3].copy(),  # normalised thrust vector, ENU
                "torque_norm": o[:, O_TQ_NORM:O_TQ_NORM + 3].copy(),   # rate-loop output, PX4 normalised
                "q_sp": o[:, O_QSP:O_QSP + 4].copy(),
                "rates_sp": o[:, O_RSP:O_RSP + 3].copy()}


def make_px4_cascade(params: VehicleParams, gains: str | Path | Px4CascadeGains = "px4", n: int = 1,
                     **overrides: float) -> Px4Cascade:
    """A `Px4Cascade` from a gain file (or gains) with flat overrides `section__key=value`, e.g.
    `rate__mc_rollrate_p=0.2`."""
    g = gains if isinstance(gains, Px4CascadeGains) else Px4CascadeGains.load(gains)
    tables = {name: dataclasses.asdict(getattr(g, name)) for name in _SECTIONS}
    for key, value in overrides.items():
        section, _, name = key.partition("__")
        if section not in tables or name not in tables[section]:
            raise GainsError(f"<override>: {section}.{name}: unknown gain")
        tables[section][name] = value
    return Px4Cascade(params, Px4CascadeGains.from_dict(tables, "<override>"), n)
