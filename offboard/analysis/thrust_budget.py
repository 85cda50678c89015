"""The thrust a reference asks of a vehicle, against what its motors can give (issue 25).

Along a reference (p_d, v_d, a_d) the thrust that flies it exactly, from the translational dynamics
m dV/dt = T R e3 - m g e3 - K_d V + d1 (control-law.md section 1; world ENU), is

    T_need(t) = || m (a_d + g e3) + K_d v_d - d1(t) ||      [N]

with the vehicle's TRUE mass and drag and the disturbance d1 [N, ENU]. Its share of the maximum thrust
4 K_T u_max^2 is what is left for the attitude: at the top of the motor range every roll, pitch or yaw torque is
paid for in thrust (the mixer lowers the collective, never raises it: `sitl_plant.vehicle.mixer`). Rotor drag,
the attitude's own transients and the motor lag are not in it, so a share near 100 % is a lower bound on trouble.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.controllers.base import Trajectory
from sitl_plant.disturbances import Disturbance
from sitl_plant.vehicle.params import VehicleParams


@dataclass(frozen=True)
class ThrustBudget:
    t_s: np.ndarray           # (K,) sample times [s]
    need_n: np.ndarray        # (K,) T_need [N]
    max_thrust_n: float       # 4 K_T u_max^2 of the true vehicle [N]
    hover_share: float        # m g / T_max

    @property
    def share(self) -> np.ndarray:
        """(K,) T_need / T_max."""
        return self.need_n / self.max_thrust_n

    def time_above(self, share: float) -> float:
        """Time [s] with T_need above `share` of T_max (uniform samples)."""
        dt = float(self.t_s[1] - self.t_s[0]) if self.t_s.size > 1 else 0.0
        return float((self.share > share).sum()) * dt


def thrust_budget(vehicle: VehicleParams, trajectory: Trajectory, t_s: np.ndarray,
                  disturbance: Disturbance | None = None) -> ThrustBudget:
    """T_need at the times t_s [s] (uniformly spaced) of `trajectory`, for the true `vehicle` under `disturbance`
    (d1 only; d2 is a torque and needs no thrust)."""
    t_s = np.asarray(t_s, dtype=float)
    g = np.array([0.0, 0.0, vehicle.gravity_m_s2])
    drag = np.asarray(vehicle.drag_n_per_m_s)
    need = np.empty(t_s.shape)
    for k, t in enumerate(t_s):
        ref = trajectory.sample(float(t))
        force = vehicle.mass_kg * (np.asarray(ref.a_enu) + g) + drag * np.asarray(ref.v_enu)
        if disturbance is not None:
            force = force - disturbance.evaluate(float(t))[0]
        need[k] = np.linalg.norm(force)
    return ThrustBudget(t_s, need, vehicle.max_thrust_n, vehicle.weight_n / vehicle.max_thrust_n)
