"""The body-rate path (SET_ATTITUDE_TARGET rates + thrust, PX4 >= 1.14): the vehicle's rate loop as a controller
models it, so that the rate setpoint can lead it.

PX4's RateControl (`sitl_plant.vehicle.px4_control.rate_step`: P on the rate error, D on the measured angular
acceleration) drives the mixer's output-space torque S_k(t) = 2 t torque_scale_k [N m per normalised torque at
collective t; roll: l K_T u_max^2 ((t + r)^2 - (t - r)^2) = 4 l K_T u_max^2 t r]. Per body axis k that closes

    (I_k + S_k K_k D_k) Omega_dot_k = S_k K_k P_k (rates_sp_k - Omega_k),

a first-order lag of time constant T_k(t) = I_k / (S_k(t) K_k P_k) + D_k / P_k (os4 at hover, PX4's defaults:
roll and pitch 46 ms, yaw 160 ms). A setpoint Omega_ref + T_k Omega_ref_dot makes that lag track Omega_ref itself
(docs/control-law-choices.md section 5 has the measurement). FF and I are left out: FF is 0 by default and I only
trims a steady error. The vehicle's own rate gains belong here when they are not PX4's defaults.
"""
from __future__ import annotations

import numpy as np

from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.px4_control import RateGains, pack_rate_gains


def rate_lag_coefficients(nominal: VehicleParams, gains: RateGains = RateGains()) -> np.ndarray:
    """(2, 3) [a_k, b_k] with T_k(t) = a_k / t + b_k [s] the rate loop's time constant per body axis (FLU roll,
    pitch, yaw) at normalised collective t; an axis with P = 0 gets 0 (no lead)."""
    packed = pack_rate_gains(gains)             # K x P, K x D: PX4's ideal form
    kp, kd = packed[0:3], packed[6:9]
    scale = Mixer(nominal).torque_scale_nm[0]
    inertia = np.asarray(nominal.inertia_kg_m2, dtype=np.float64)
    out = np.zeros((2, 3))
    for k in range(3):
        if kp[k] > 0.0:
            out[0, k] = inertia[k] / (2.0 * scale[k] * kp[k])
            out[1, k] = kd[k] / kp[k]
    return out


def rate_lag_s(coefficients: np.ndarray, thrust_normalised: float) -> np.ndarray:
    """T_k [s] (3,) at collective `thrust_normalised` (the model in Python, for tests and documentation)."""
    t = max(float(thrust_normalised), 1e-3)
    return coefficients[0] / t + coefficients[1]

