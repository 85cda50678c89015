"""Control allocation: the paper's torque matrix, its exact inverse, yaw-first desaturation, PX4 normalisation.

Physical allocation (paper, "+" frame, control-law.md section 3 "Mixer"): the rows of M map u_i^2 to
(T, tau_phi, tau_theta, tau_psi) [N, N m, body FLU]:

    T         = K_T (u1^2 + u2^2 + u3^2 + u4^2)
    tau_phi   = l K_T (u4^2 - u2^2)
    tau_theta = l K_T (u1^2 - u3^2)
    tau_psi   = K_D (u1^2 - u2^2 + u3^2 - u4^2)

One geometric kernel (`mix_one`) serves two spaces. It maps (r, p, y, t) to four values

    v1 = t + p + y      v2 = t - r - y      v3 = t - p + y      v4 = t + r - y

desaturated into [lo, 1] (below); `realised_one` is its exact linear inverse.

- Physical (`motor_speeds`; the controllers' nominal mixers): v_i = s_i = u_i^2 / u_max^2 with the force-linear
  scales t = T / (4 K_T u_max^2), r = tau_phi / (2 l K_T u_max^2), p = tau_theta / (2 l K_T u_max^2),
  y = tau_psi / (4 K_D u_max^2) (`thrust_scale_n`, `torque_scale_nm`), so that v = M^-1 (T, tau) / u_max^2 exactly;
  lo = s_min = (u_min / u_max)^2; u_i = u_max sqrt(s_i).
- PX4 normalised (SET_ACTUATOR_CONTROL_TARGET controls, SET_ATTITUDE_TARGET thrust, PX4's rate-loop output;
  `motor_speeds_from_normalised`): v_i = out_i, PX4's actuator outputs. PX4 v1.13's `MultirotorMixer` mixes the
  controls linearly into outputs, and PX4 SITL's simulated motors turn an output into a rotor speed linearly
  (gazebo `motor_model`: omega = out * maxRotVelocity), so u_i = u_max out_i, thrust grows with out^2 and a vehicle
  hovers at sqrt(m g / (4 K_T u_max^2)) (os4: 0.75); lo = out_min = u_min / u_max. A plant that receives these
  controls mixes them with its TRUE u_min, u_max and realises K_T,true u_i^2: the offboard side computed them with
  its NOMINAL parameters, which is where the paper's actuator uncertainty enters (Delta_V, Delta_Omega of (x2)/(x4)).
- `normalise(T, tau)` gives the PX4 controls that reproduce the physical allocation's motor speeds: u_i from the
  physical path, out_i = u_i / u_max, controls = `realised_one(out)`; `denormalise(controls)` = the wrench of
  u_max mix(controls). With nominal = true the two paths give the same motor speeds.

Desaturation priority (each step only if the previous one left a value outside [lo, 1]):
1. yaw: scale y by the largest k_y in [0, 1] that fits (K_D/(l K_T) ~ 0.1 on set A: yaw has the least authority and
   the least importance for tracking, control-law.md section 3);
2. thrust, downwards only: lower t as far as needed for the highest value to fit, but no lower than the level at
   which the lowest would leave its range (if roll/pitch span more than the range, t goes to the middle of the
   band). Thrust is never raised. This is PX4 v1.13's airmode-off mixer (`MultirotorMixer::mix_airmode_disabled`:
   "never allow to increase the thrust to unsaturate a motor", thrust reduce-only, then roll/pitch): a tilted
   vehicle that keeps its attitude authority can recover the lost thrust, one that loses it cannot steer its thrust
   vector at all;
3. roll and pitch: scale (r, p) by one common factor k_rp in [0, 1] (PX4 scales roll then pitch; one factor keeps
   the torque direction, so the attitude error is corrected along the same axis);
4. clip each value into [lo, 1]. Every path ends with this clip: the earlier steps are exact only up to rounding
   (a fitted yaw can leave s_i = -3e-17, and sqrt of it is NaN), and only a thrust beyond the range itself moves a
   value by more than rounding here.
As in PX4 v1.13's `MultirotorMixer::mix`, the normalised inputs are first constrained (roll, pitch, yaw to [-1, 1],
thrust to [0, 1]); physically feasible commands never reach those bounds (|r|, |p|, |y| <= 1/2).

`saturated` is true whenever any scale factor is below one or anything was clipped beyond rounding.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.params import VehicleParams

# Relative slack when testing a value against its bounds, so that rounding of an exactly feasible command (e.g. a
# motor at exactly u_max) does not count as saturation.
_FEASIBLE_TOL = 1e-12

# Coefficients of (r, p, y) in v_i = t + R_i r + P_i p + Y_i y, i = rotor 1..4 (module docstring).
_ROLL_COEF = (0.0, -1.0, 0.0, 1.0)
_PITCH_COEF = (1.0, 0.0, -1.0, 0.0)
_YAW_COEF = (1.0, -1.0, 1.0, -1.0)


class MixerError(ValueError):
    """Inconsistent batch sizes between a mixer's parameter sets and a call's arrays."""


@njit(cache=True)
def _fit_scale(base, coef, lo: float) -> float:
    """Largest k in [0, 1] with base_i + k coef_i in [lo, 1] for all i, given base_i already in range."""
    k = 1.0
    for i in range(4):
        c = coef[i]
        if c > 0.0:
            room = 1.0 - base[i]
        elif c < 0.0:
            room = base[i] - lo
        else:
            continue
        k = min(k, max(room, 0.0) / abs(c))
    return k


@njit(cache=True)
def _in_range(v: np.ndarray, lo: float) -> bool:
    for i in range(4):
        if v[i] > 1.0 + _FEASIBLE_TOL or v[i] < lo - _FEASIBLE_TOL:
            return False
    return True


@njit(cache=True)
def _clip_into(v: np.ndarray, lo: float) -> None:
    """Step 4, and the exit of every path: v_i into [lo, 1] (removes rounding of the exact steps, see docstring)."""
    for i in range(4):
        v[i] = min(max(v[i], lo), 1.0)


@njit(cache=True)
def _max4(d) -> float:
    """d.max() of 4 values (array or tuple), NaN if any is (numpy's rule), as a loop: numpy's reduction compiles
    for seconds."""
    m = d[0]
    for i in range(1, 4):
        if d[i] > m or d[i] != d[i]:
            m = d[i]
    return m


@njit(cache=True)
def _min4(d) -> float:
    """d.min() of 4 values (array or tuple), NaN if any is (numpy's rule), as a loop."""
    m = d[0]
    for i in range(1, 4):
        if d[i] < m or d[i] != d[i]:
            m = d[i]
    return m


@njit(cache=True)
def mix_one(roll: float, pitch: float, yaw: float, thrust: float, lo: float, v_out: np.ndarray) -> bool:
    """Controls (r, p, y, t) of one vehicle -> the four values v_i in [lo, 1] in v_out (4,); returns `saturated`.

    v_i = s_i = u_i^2 / u_max^2 with lo = s_min for the physical scales, v_i = out_i with lo = out_min for PX4's
    normalised controls (module docstring). The desaturation steps are those of the module docstring; v_out is
    always inside [lo, 1]. Callable from other numba kernels.
    """
    r, p, y, t = roll, pitch, yaw, thrust
    # PX4 v1.13 MultirotorMixer::mix constrains its inputs before mixing.
    r, p, y = min(max(r, -1.0), 1.0), min(max(p, -1.0), 1.0), min(max(y, -1.0), 1.0)
    t = min(max(t, 0.0), 1.0)
    sat = r != roll or p != pitch or y != yaw or t != thrust
    # roll/pitch and yaw parts of v_i, as tuples: no array allocated per call (10 % of a controller step)
    rc, pc, yw = _ROLL_COEF, _PITCH_COEF, _YAW_COEF
    d = (rc[0] * r + pc[0] * p, rc[1] * r + pc[1] * p, rc[2] * r + pc[2] * p, rc[3] * r + pc[3] * p)
    yc = (yw[0] * y, yw[1] * y, yw[2] * y, yw[3] * y)
    for i in range(4):
        v_out[i] = t + d[i] + yc[i]
    if _in_range(v_out, lo):
        _clip_into(v_out, lo)
        return sat
    sat = True
    for i in range(4):
        v_out[i] = t + d[i]
    if _in_range(v_out, lo):
        # Step 1: only yaw is infeasible; keep thrust, roll and pitch exactly.
        k_y = _fit_scale(v_out, yc, lo)
        for i in range(4):
            v_out[i] += k_y * yc[i]
        _clip_into(v_out, lo)
        return sat
    # Step 2: yaw is dropped; lower thrust (never raise it) to make room at the top.
    t_top = 1.0 - _max4(d)       # highest thrust with the highest value in range
    t_bottom = lo - _min4(d)     # lowest thrust with the lowest value in range
    if t_top >= t_bottom:
        t = min(t, t_top)
    else:
        t = min(t, 0.5 * (t_top + t_bottom))
    # Step 3: scale roll and pitch together around the kept thrust.
    b = min(max(t, lo), 1.0)
    k_rp = _fit_scale((b, b, b, b), d, lo)
    for i in range(4):
        v_out[i] = t + k_rp * d[i]
    _clip_into(v_out, lo)        # step 4: only a thrust beyond the range itself is still outside here
    return sat


@njit(cache=True)
def realised_one(v: np.ndarray, out: np.ndarray) -> None:
    """The controls (roll, pitch, yaw, thrust) into out (4,) that `mix_one` maps to v (4,): its linear inverse."""
    out[0] = 0.5 * (v[3] - v[1])
    out[1] = 0.5 * (v[0] - v[2])
    out[2] = 0.25 * (v[0] - v[1] + v[2] - v[3])
    out[3] = 0.25 * (v[0] + v[1] + v[2] + v[3])


@njit(cache=True)
def speed_from_s(s: float, u_max: float) -> float:
    """Motor speed [rad/s] of s = u^2 / u_max^2; s below zero (never from `mix_one`) counts as zero, never NaN."""
    return u_max * math.sqrt(max(s, 0.0))


@njit(cache=True)
def _physical_batch(thrust: np.ndarray, torque: np.ndarray, thrust_scale: np.ndarray, torque_scale: np.ndarray,
                    s_min: np.ndarray, u_max: np.ndarray, u_out: np.ndarray, sat_out: np.ndarray) -> None:
    shared = s_min.shape[0] == 1
    s = np.empty(4)
    for i in range(thrust.shape[0]):
        j = 0 if shared else i
        sat_out[i] = mix_one(torque[i, 0] / torque_scale[j, 0], torque[i, 1] / torque_scale[j, 1],
                             torque[i, 2] / torque_scale[j, 2], thrust[i] / thrust_scale[j], s_min[j], s)
        for m in range(4):
            u_out[i, m] = speed_from_s(s[m], u_max[j])


@njit(cache=True)
def _output_batch(controls: np.ndarray, out_min: np.ndarray, u_max: np.ndarray,
                  u_out: np.ndarray, sat_out: np.ndarray) -> None:
    shared = out_min.shape[0] == 1
    out = np.empty(4)
    for i in range(controls.shape[0]):
        j = 0 if shared else i
        sat_out[i] = mix_one(controls[i, 0], controls[i, 1], controls[i, 2], controls[i, 3], out_min[j], out)
        for m in range(4):
            u_out[i, m] = u_max[j] * out[m]      # PX4 SITL motor model: rotor speed linear in the output


@njit(cache=True)
def _realised_batch(u: np.ndarray, u_max: np.ndarray, out: np.ndarray) -> None:
    shared = u_max.shape[0] == 1
    v = np.empty(4)
    for i in range(u.shape[0]):
        j = 0 if shared else i
        for m in range(4):
            v[m] = u[i, m] / u_max[j]
        realised_one(v, out[i])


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
    1..4], PX4 normalised controls (N, 4) [roll, pitch, yaw, thrust] (output space, module docstring).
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
        self.out_min = self.u_min / self.u_max                                # lowest PX4 output
        self.s_min = self.out_min ** 2                                        # lowest u_i^2 / u_max^2
        umax2 = self.u_max ** 2
        # Physical (force-linear) scales of the physical kernel's controls, not PX4's normalised ones.
        self.thrust_scale_n = 4.0 * self.kt * umax2                           # (P,) thrust of t = 1 (= max thrust)
        self.torque_scale_nm = np.stack([2.0 * self.arm * self.kt * umax2,    # (P, 3) torque of r, p, y = 1
                                         2.0 * self.arm * self.kt * umax2,
                                         4.0 * self.kd * umax2], axis=1)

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

    def motor_speeds(self, thrust_n: np.ndarray, torque_flu_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, tau) -> (u_cmd (N, 4) [rad/s], saturated (N,) bool): M^-1, yaw-first desaturation, clip."""
        thrust, torque = self._wrench_args(thrust_n, torque_flu_nm)
        u, sat = np.empty((thrust.shape[0], 4)), np.empty(thrust.shape[0], dtype=np.bool_)
        _physical_batch(thrust, torque, self.thrust_scale_n, self.torque_scale_nm, self.s_min, self.u_max, u, sat)
        return u, sat

    def normalise(self, thrust_n: np.ndarray, torque_flu_nm: np.ndarray) -> np.ndarray:
        """(T (N,) [N], tau (N, 3) [N m]) -> PX4 group-0 controls (N, 4) [roll, pitch, yaw, thrust] that reproduce
        `motor_speeds(T, tau)` through `motor_speeds_from_normalised` (so already desaturated, within range)."""
        u, _ = self.motor_speeds(thrust_n, torque_flu_nm)
        return self.realised_normalised(u)

    def denormalise(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PX4 group-0 controls (N, 4) -> (T (N,) [N], tau (N, 3) [N m]) they realise with this mixer's
        parameters: the wrench of u_max mix(controls)."""
        return self.wrench(self.motor_speeds_from_normalised(controls)[0])

    def normalised_thrust(self, thrust_n: np.ndarray) -> np.ndarray:
        """PX4 collective thrust (N,) in [0, 1] that gives thrust_n (N,) [N] at zero torque:
        sqrt(T / (4 K_T u_max^2)) (SET_ATTITUDE_TARGET.thrust, MPC_THR_HOVER at T = m g)."""
        thrust = np.ascontiguousarray(thrust_n, dtype=np.float64).reshape(-1)
        self._check_n(thrust.shape[0])
        return np.sqrt(np.clip(thrust / self.thrust_scale_n, 0.0, 1.0))

    def motor_speeds_from_normalised(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PX4 group-0 controls (N, 4) -> (u_cmd (N, 4) [rad/s], saturated (N,)): mixed in output space by
        geometry, desaturated into [out_min, 1], u_i = u_max out_i."""
        c = self._batch(controls, 4)
        u, sat = np.empty((c.shape[0], 4)), np.empty(c.shape[0], dtype=np.bool_)
        _output_batch(c, self.out_min, self.u_max, u, sat)
        return u, sat

    def realised_normalised(self, u_rad_s: np.ndarray) -> np.ndarray:
        """The PX4 controls (N, 4) [roll, pitch, yaw, thrust] that motor speeds (N, 4) realise: the linear inverse
        of the output-space mix on u / u_max (for PX4's saturation flags)."""
        u = self._batch(u_rad_s, 4)
        out = np.empty((u.shape[0], 4))
        _realised_batch(u, self.u_max, out)
        return out

    def _wrench_args(self, thrust_n: np.ndarray, torque_flu_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        thrust = np.ascontiguousarray(thrust_n, dtype=np.float64).reshape(-1)
        torque = self._batch(torque_flu_nm, 3)
        if torque.shape[0] != thrust.shape[0]:
            raise MixerError(f"mixer: thrust has {thrust.shape[0]} rows, torque {torque.shape[0]}")
        return thrust, torque

    def _batch(self, a: np.ndarray, width: int) -> np.ndarray:
        arr = np.ascontiguousarray(a, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != width:
            raise MixerError(f"mixer: expected an (N, {width}) array, got shape {arr.shape}")
        self._check_n(arr.shape[0])
        return arr

    def _check_n(self, n: int) -> None:
        if self.n_sets != 1 and n != self.n_sets:
            raise MixerError(f"mixer: {self.n_sets} parameter sets but {n} vehicles")
