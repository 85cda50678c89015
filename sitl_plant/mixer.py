"""Control allocation: the paper's torque matrix, its exact inverse, yaw-first desaturation, PX4 normalisation.

Physical allocation (paper, "+" frame, control-law.md section 3 "Mixer"): the rows of M map u_i^2 to
(T, tau_phi, tau_theta, tau_psi) [N, N m, body FLU]:

    T         = K_T (u1^2 + u2^2 + u3^2 + u4^2)
    tau_phi   = l K_T (u4^2 - u2^2)
    tau_theta = l K_T (u1^2 - u3^2)
    tau_psi   = K_D (u1^2 - u2^2 + u3^2 - u4^2)

Normalised controls (PX4 v1.13 SET_ACTUATOR_CONTROL_TARGET group 0, controls[0..3] = roll, pitch, yaw in [-1, 1]
and thrust in [0, 1]), as the project defines them:

    thrust = T / (4 K_T u_max^2)       roll = tau_phi / (2 l K_T u_max^2)
    pitch  = tau_theta / (2 l K_T u_max^2)      yaw = tau_psi / (4 K_D u_max^2)

With these scales M^-1 becomes pure geometry (s_i = u_i^2 / u_max^2):

    s1 = t + p + y      s2 = t - r - y      s3 = t - p + y      s4 = t + r - y

so every allocation here, physical or normalised, runs through one kernel on (r, p, y, t). Physical commands are
first normalised with this mixer's parameters. A plant that receives normalised controls mixes them by geometry
alone and realises thrust with its TRUE K_T: the offboard side normalised with its NOMINAL K_T, K_D, l, which is
where the paper's actuator uncertainty enters (Delta_V, Delta_Omega of (x2)/(x4)).

Desaturation priority (each step only if the previous one left a motor outside [u_min^2, u_max^2]):
1. yaw: scale y by the largest k_y in [0, 1] that fits (K_D/(l K_T) ~ 0.1 on set A: yaw has the least authority and
   the least importance for tracking, control-law.md section 3);
2. thrust, downwards only: lower t as far as needed for the highest motor to fit, but no lower than the level at
   which the lowest motor would leave its range (if roll/pitch span more than the motor range, t goes to the
   middle of the band). Thrust is never raised. This is PX4 v1.13's airmode-off mixer
   (`MultirotorMixer::mix_airmode_disabled`: "never allow to increase the thrust to unsaturate a motor", thrust
   reduce-only, then roll/pitch): a tilted vehicle that keeps its attitude authority can recover the lost thrust,
   one that loses it cannot steer its thrust vector at all;
3. roll and pitch: scale (r, p) by one common factor k_rp in [0, 1] (PX4 scales roll then pitch; one factor keeps
   the torque direction, so the attitude error is corrected along the same axis);
4. clip each s_i into [s_min, 1] (only a thrust beyond the motor range itself gets here); u_i = u_max sqrt(s_i).
As in PX4 v1.13's `MultirotorMixer::mix`, the normalised inputs are first constrained (roll, pitch, yaw to [-1, 1],
thrust to [0, 1]); physically feasible commands never reach those bounds (|r|, |p|, |y| <= 1/2).

`saturated` is true whenever any scale factor is below one or anything was clipped.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from sitl_plant.params import VehicleParams

# Relative slack when testing s_i against its bounds, so that rounding of an exactly feasible command (e.g. a motor
# at exactly u_max) does not count as saturation.
_FEASIBLE_TOL = 1e-12

# Coefficients of (r, p, y) in s_i = t + R_i r + P_i p + Y_i y, i = rotor 1..4 (module docstring).
_ROLL_COEF = (0.0, -1.0, 0.0, 1.0)
_PITCH_COEF = (1.0, 0.0, -1.0, 0.0)
_YAW_COEF = (1.0, -1.0, 1.0, -1.0)


class MixerError(ValueError):
    """Inconsistent batch sizes between a mixer's parameter sets and a call's arrays."""


@njit(cache=True)
def _fit_scale(base: np.ndarray, coef: np.ndarray, s_min: float) -> float:
    """Largest k in [0, 1] with base_i + k coef_i in [s_min, 1] for all i, given base_i already in range."""
    k = 1.0
    for i in range(4):
        c = coef[i]
        if c > 0.0:
            room = 1.0 - base[i]
        elif c < 0.0:
            room = base[i] - s_min
        else:
            continue
        k = min(k, max(room, 0.0) / abs(c))
    return k


@njit(cache=True)
def _in_range(s: np.ndarray, s_min: float) -> bool:
    for i in range(4):
        if s[i] > 1.0 + _FEASIBLE_TOL or s[i] < s_min - _FEASIBLE_TOL:
            return False
    return True


@njit(cache=True)
def mix_one(roll: float, pitch: float, yaw: float, thrust: float, s_min: float, s_out: np.ndarray) -> bool:
    """Normalised controls of one vehicle -> s_i = u_i^2 / u_max^2 in s_out (4,); returns `saturated`.

    The desaturation steps are those of the module docstring. Callable from other numba kernels.
    """
    r, p, y, t = roll, pitch, yaw, thrust
    # PX4 v1.13 MultirotorMixer::mix constrains its inputs before mixing.
    r, p, y = min(max(r, -1.0), 1.0), min(max(p, -1.0), 1.0), min(max(y, -1.0), 1.0)
    t = min(max(t, 0.0), 1.0)
    sat = r != roll or p != pitch or y != yaw or t != thrust
    d = np.empty(4)        # roll/pitch part of s_i
    yc = np.empty(4)       # yaw part of s_i
    for i in range(4):
        d[i] = _ROLL_COEF[i] * r + _PITCH_COEF[i] * p
        yc[i] = _YAW_COEF[i] * y
        s_out[i] = t + d[i] + yc[i]
    if _in_range(s_out, s_min):
        return sat
    sat = True
    for i in range(4):
        s_out[i] = t + d[i]
    if _in_range(s_out, s_min):
        # Step 1: only yaw is infeasible; keep thrust, roll and pitch exactly.
        k_y = _fit_scale(s_out, yc, s_min)
        for i in range(4):
            s_out[i] += k_y * yc[i]
        return sat
    # Step 2: yaw is dropped; lower thrust (never raise it) to make room at the top.
    t_top = 1.0 - d.max()        # highest thrust with the highest motor in range
    t_bottom = s_min - d.min()   # lowest thrust with the lowest motor in range
    if t_top >= t_bottom:
        t = min(t, t_top)
    else:
        t = min(t, 0.5 * (t_top + t_bottom))
    # Step 3: scale roll and pitch together around the kept thrust.
    base = np.full(4, min(max(t, s_min), 1.0))
    k_rp = _fit_scale(base, d, s_min)
    for i in range(4):
        # Step 4: clip (only a thrust beyond the motor range itself is still outside here).
        s_out[i] = min(max(t + k_rp * d[i], s_min), 1.0)
    return sat


@njit(cache=True)
def realised_one(s: np.ndarray, out: np.ndarray) -> None:
    """Normalised controls (roll, pitch, yaw, thrust) into out (4,) that s_i = u_i^2 / u_max^2 (4,) produce."""
    out[0] = 0.5 * (s[3] - s[1])
    out[1] = 0.5 * (s[0] - s[2])
    out[2] = 0.25 * (s[0] - s[1] + s[2] - s[3])
    out[3] = 0.25 * (s[0] + s[1] + s[2] + s[3])


@njit(cache=True)
def _realised_batch(u: np.ndarray, u_max: np.ndarray, out: np.ndarray) -> None:
    shared = u_max.shape[0] == 1
    s = np.empty(4)
    for i in range(u.shape[0]):
        j = 0 if shared else i
        for m in range(4):
            s[m] = (u[i, m] / u_max[j]) ** 2
        realised_one(s, out[i])


@njit(cache=True)
def _mix_batch(controls: np.ndarray, s_min: np.ndarray, u_max: np.ndarray,
               u_out: np.ndarray, sat_out: np.ndarray) -> None:
    n = controls.shape[0]
    shared = s_min.shape[0] == 1
    s = np.empty(4)
    for i in range(n):
        j = 0 if shared else i
        sat_out[i] = mix_one(controls[i, 0], controls[i, 1], controls[i, 2], controls[i, 3], s_min[j], s)
        for m in range(4):
            u_out[i, m] = u_max[j] * math.sqrt(s[m])


@njit(cache=True)
def _normalise_batch(thrust: np.ndarray, torque: np.ndarray, thrust_scale: np.ndarray, torque_scale: np.ndarray,
                     out: np.ndarray) -> None:
    shared = thrust_scale.shape[0] == 1
    for i in range(thrust.shape[0]):
        j = 0 if shared else i
        out[i, 0] = torque[i, 0] / torque_scale[j, 0]
        out[i, 1] = torque[i, 1] / torque_scale[j, 1]
        out[i, 2] = torque[i, 2] / torque_scale[j, 2]
        out[i, 3] = thrust[i] / thrust_scale[j]


@njit(cache=True)
def _wrench_batch(u: np.ndarray, kt: np.ndarray, kd: np.ndarray, arm: np.ndarray,
                  thrust_out: np.ndarray, torque_out: np.ndarray) -> None:
    shared = kt.shape[0] == 1
    for i in range(u.shape[0]):
        j = 0 if shared else i
        s1, s2, s3, s4 = u[i, 0] ** 2, u[i, 1] ** 2, u[i, 2] ** 2, u[i, 3] ** 2
        thrust_out[i] = kt[j] * (s1 + s2 + s3 + s4)
        torque_out[i, 0] = arm[j] * kt[j] * (s4 - s2)
        torque_out[i, 1] = arm[j] * kt[j] * (s1 - s3)
        torque_out[i, 2] = kd[j] * (s1 - s2 + s3 - s4)


def allocation_matrix(kt: float, kd: float, arm: float) -> np.ndarray:
    """M (4x4): u_i^2 -> (T, tau_phi, tau_theta, tau_psi), the paper's torque matrix."""
    return np.array([[kt, kt, kt, kt],
                     [0.0, -arm * kt, 0.0, arm * kt],
                     [arm * kt, 0.0, -arm * kt, 0.0],
                     [kd, -kd, kd, -kd]])


def allocation_matrix_inv(kt: float, kd: float, arm: float) -> np.ndarray:
    """M^-1 in closed form (control-law.md section 3): (T, tau) -> u_i^2."""
    a, b, c = 1.0 / (4.0 * kt), 1.0 / (2.0 * arm * kt), 1.0 / (4.0 * kd)
    return np.array([[a, 0.0, b, c],
                     [a, -b, 0.0, -c],
                     [a, 0.0, -b, c],
                     [a, b, 0.0, -c]])


class Mixer:
    """Allocation for one parameter set (shared by any batch size) or one set per vehicle (batch of P = N).

    Arrays are batch-first: thrust (N,) [N], torque (N, 3) [N m, body FLU], motor speeds (N, 4) [rad/s, rotor
    1..4], normalised controls (N, 4) [roll, pitch, yaw, thrust].
    """

    def __init__(self, params: VehicleParams | Sequence[VehicleParams]):
        sets = [params] if isinstance(params, VehicleParams) else list(params)
        if not sets:
            raise MixerError("mixer: needs at least one parameter set")
        self._single = isinstance(params, VehicleParams)
        self.kt = np.array([p.thrust_coeff_n_s2_per_rad2 for p in sets])      # K_T [N s^2]
        self.kd = np.array([p.yaw_drag_coeff_nm_s2_per_rad2 for p in sets])   # K_D [N m s^2]
        self.arm = np.array([p.arm_length_m for p in sets])                   # l [m]
        self.u_min = np.array([p.motor_speed_min_rad_s for p in sets])        # [rad/s]
        self.u_max = np.array([p.motor_speed_max_rad_s for p in sets])        # [rad/s]
        if np.any(self.kd <= 0.0):
            raise MixerError("mixer: yaw_drag_coeff_nm_s2_per_rad2 must be > 0 to allocate yaw torque")
        self.s_min = (self.u_min / self.u_max) ** 2                           # lowest u_i^2 / u_max^2
        umax2 = self.u_max ** 2
        self.thrust_scale_n = 4.0 * self.kt * umax2                           # (P,) thrust of controls[3] = 1
        self.torque_scale_nm = np.stack([2.0 * self.arm * self.kt * umax2,    # (P, 3) torque of controls = 1
                                         2.0 * self.arm * self.kt * umax2,
                                         4.0 * self.kd * umax2], axis=1)

    @classmethod
    def from_params(cls, params: VehicleParams | Sequence[VehicleParams]) -> "Mixer":
        return cls(params)

    @property
    def n_sets(self) -> int:
        """P, the number of parameter sets (1: shared by every vehicle)."""
        return self.kt.shape[0]

    @property
    def M(self) -> np.ndarray:
        """The torque matrix: (4, 4) for one parameter set, (P, 4, 4) for a batch."""
        mats = np.stack([allocation_matrix(*k) for k in zip(self.kt, self.kd, self.arm)])
        return mats[0] if self._single else mats

    @property
    def M_inv(self) -> np.ndarray:
        """Its exact closed-form inverse, same shape as `M`."""
        mats = np.stack([allocation_matrix_inv(*k) for k in zip(self.kt, self.kd, self.arm)])
        return mats[0] if self._single else mats

    def wrench(self, u_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motor speeds (N, 4) [rad/s] -> (thrust (N,) [N], torque (N, 3) [N m, FLU])."""
        u = self._batch(u_rad_s, 4)
        thrust, torque = np.empty(u.shape[0]), np.empty((u.shape[0], 3))
        _wrench_batch(u, self.kt, self.kd, self.arm, thrust, torque)
        return thrust, torque

    def normalise(self, thrust_n: np.ndarray, torque_flu_nm: np.ndarray) -> np.ndarray:
        """(T (N,) [N], tau (N, 3) [N m]) -> PX4 group-0 controls (N, 4) [roll, pitch, yaw, thrust], unclipped."""
        thrust = np.ascontiguousarray(thrust_n, dtype=np.float64).reshape(-1)
        torque = self._batch(torque_flu_nm, 3)
        if torque.shape[0] != thrust.shape[0]:
            raise MixerError(f"mixer: thrust has {thrust.shape[0]} rows, torque {torque.shape[0]}")
        self._check_n(thrust.shape[0])
        out = np.empty((thrust.shape[0], 4))
        _normalise_batch(thrust, torque, self.thrust_scale_n, self.torque_scale_nm, out)
        return out

    def denormalise(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PX4 group-0 controls (N, 4) -> (T (N,) [N], tau (N, 3) [N m]) with this mixer's parameters."""
        c = self._batch(controls, 4)
        return c[:, 3] * self.thrust_scale_n, c[:, :3] * self.torque_scale_nm

    def motor_speeds(self, thrust_n: np.ndarray, torque_flu_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, tau) -> (u_cmd (N, 4) [rad/s], saturated (N,) bool): M^-1, yaw-first desaturation, clip."""
        return self.motor_speeds_from_normalised(self.normalise(thrust_n, torque_flu_nm))

    def motor_speeds_from_normalised(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PX4 group-0 controls (N, 4) -> (u_cmd (N, 4) [rad/s], saturated (N,)) by geometry and u_min/u_max only."""
        c = self._batch(controls, 4)
        u, sat = np.empty((c.shape[0], 4)), np.empty(c.shape[0], dtype=np.bool_)
        _mix_batch(c, self.s_min, self.u_max, u, sat)
        return u, sat

    def realised_normalised(self, u_rad_s: np.ndarray) -> np.ndarray:
        """The controls (N, 4) [roll, pitch, yaw, thrust] that motor speeds (N, 4) realise (for saturation flags)."""
        u = self._batch(u_rad_s, 4)
        out = np.empty((u.shape[0], 4))
        _realised_batch(u, self.u_max, out)
        return out

    def _batch(self, a: np.ndarray, width: int) -> np.ndarray:
        arr = np.ascontiguousarray(a, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != width:
            raise MixerError(f"mixer: expected an (N, {width}) array, got shape {arr.shape}")
        self._check_n(arr.shape[0])
        return arr

    def _check_n(self, n: int) -> None:
        if self.n_sets != 1 and n != self.n_sets:
            raise MixerError(f"mixer: {self.n_sets} parameter sets but {n} vehicles")
