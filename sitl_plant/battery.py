"""The simulated flight battery: current from the rotors' shaft power, charge used, voltage with sag (pure, no I/O).

Model (docs/sitl-plant.md, "Battery"):
- power: each rotor's aerodynamic shaft power is its drag torque times its speed, K_D u_i^2 * u_i (the same K_D
  that gives the model's yaw reaction torque, sitl_plant.model), so the battery sees exactly the rotors the
  physics flies; the electrical power is their sum over ELECTRICAL_EFFICIENCY (motors and ESCs);
- open-circuit voltage linear in the state of charge between BAT1_V_EMPTY and BAT1_V_CHARGED per cell (the
  curve PX4's battery.cpp inverts for its voltage-based estimate), times BAT1_N_CELLS;
- terminal voltage V = V_oc - I * BAT1_R_INTERNAL, with the current I that delivers the power at that voltage
  (P = V I, the smaller root of R I^2 - V_oc I + P = 0); charge used is the integral of I.
It reads the plant, never writes it: thrust is not limited by an empty battery, as in PX4 SITL (whose
battery_simulator drains linearly in time while armed, down to SIM_BAT_MIN_PCT, with no current at all).
The parameters are read from the live parameter values at every update, so a PARAM_SET applies at once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_plant.vehicle.params import VehicleParams

# Shaft power / electrical power of motor and ESC together: a typical small brushless drive at hover load.
ELECTRICAL_EFFICIENCY = 0.7
MAH_PER_AS = 1.0 / 3.6             # 1 A s = 1/3.6 mAh


@dataclass(frozen=True)
class BatteryState:
    """The battery at one instant, in BATTERY_STATUS's terms."""
    voltage_v: float               # terminal voltage [V] (open-circuit minus the sag)
    current_a: float               # [A], positive when discharging
    used_mah: float                # charge drawn since start [mAh]
    remaining: float               # state of charge [0, 1] from the charge used
    n_cells: int


NO_BATTERY = BatteryState(voltage_v=math.nan, current_a=math.nan, used_mah=math.nan, remaining=math.nan, n_cells=0)


def shaft_power_w(kd_nm_s2: float, speeds_rad_s) -> float:
    """Sum over rotors of drag torque times speed, K_D u^3 [W] (speeds [rad/s], taken as their magnitudes)."""
    return kd_nm_s2 * sum(abs(u) ** 3 for u in speeds_rad_s)


def open_circuit_v(values: dict[str, float], remaining: float) -> float:
    """The pack's open-circuit voltage [V] at a state of charge `remaining` in [0, 1]."""
    cell = values["BAT1_V_EMPTY"] + remaining * (values["BAT1_V_CHARGED"] - values["BAT1_V_EMPTY"])
    return cell * int(values["BAT1_N_CELLS"])


def current_for_power(v_oc: float, r_ohm: float, power_w: float) -> float:
    """The current [A] that delivers `power_w` at the terminals of a source v_oc behind r_ohm; beyond the source's
    maximum power (v_oc^2 / 4 R) the current of that maximum."""
    if power_w <= 0.0 or v_oc <= 0.0:
        return 0.0
    if r_ohm <= 0.0:
        return power_w / v_oc
    disc = v_oc * v_oc - 4.0 * r_ohm * power_w
    return (v_oc - math.sqrt(disc)) / (2.0 * r_ohm) if disc > 0.0 else v_oc / (2.0 * r_ohm)


class Battery:
    """One battery fed by vehicle 0's rotors; `update(t, speeds)` after every physics advance."""

    def __init__(self, values: dict[str, float], params: VehicleParams) -> None:
        self.values = values                       # the parameter store's live values (BAT1_*)
        self._kd = params.yaw_drag_coeff_nm_s2_per_rad2
        self._u_max = params.motor_speed_max_rad_s
        self._t = 0.0
        self.used_mah = 0.0
        self.current_a = 0.0
        self.power_w = 0.0                         # electrical [W]

    def update(self, t: float, speeds_rad_s: np.ndarray) -> None:
        """Advance to time t [s]: the current drawn since the last update is charged, then the new current is the
        one the rotor speeds now need (held until the next update). Speeds are clipped to the motors' range: a
        broken state (the core resets it) draws no absurd charge."""
        dt = t - self._t
        self._t = t
        if dt > 0.0:
            self.used_mah += self.current_a * dt * MAH_PER_AS
        u_max = self._u_max
        speeds = [min(abs(u), u_max) if u == u else 0.0 for u in np.asarray(speeds_rad_s, dtype=float).tolist()]
        self.power_w = shaft_power_w(self._kd, speeds) / ELECTRICAL_EFFICIENCY
        v = self.values
        self.current_a = current_for_power(open_circuit_v(v, self.remaining()), v["BAT1_R_INTERNAL"], self.power_w)

    def remaining(self) -> float:
        """State of charge [0, 1] from the charge used and BAT1_CAPACITY."""
        return min(1.0, max(0.0, 1.0 - self.used_mah / self.values["BAT1_CAPACITY"]))

    def state(self) -> BatteryState:
        v = self.values
        remaining = self.remaining()
        voltage = open_circuit_v(v, remaining) - self.current_a * v["BAT1_R_INTERNAL"]
        return BatteryState(voltage_v=voltage, current_a=self.current_a, used_mah=self.used_mah, remaining=remaining,
                            n_cells=int(v["BAT1_N_CELLS"]))
