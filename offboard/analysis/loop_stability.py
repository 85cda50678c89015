"""Lag- and delay-aware stability of (adaptive) MRISE gains: the full closed loop linearised about hover
(`offboard.analysis.linearise`) over the range of true motor lag of the vehicles flown, at the sensor model's
real delay. The one implementation behind the gain checks (`offboard simulate`'s warnings), the tuner's gate
(`scenarios tune`) and the lambda-hat projection caps (issue 25).

Motor lag. `sitl_plant.uncertainty` scales the rotor inertia I_r and the motor constant k_tau independently by
(1 + delta), |delta| <= level, so the true lag tau_m = I_r / k_tau spans tau_nom (1 - u) / (1 + u) ...
tau_nom (1 + u) / (1 - u) at level u (`motor_lag_range_s`: 10.8-37.1 ms at +-30 % on the 20 ms os4, 16.4-24.4 ms
at +-10 %). The check linearises at LAG_POINTS lags spaced geometrically over that range (the ends included).

Delay. The sensor model's `delay_steps` delayed samples are states of the linearised map (the realistic
protocol: one control period, 2 ms; with the zero-order hold's half period the loop sees about 3 ms).

Two regimes of the tanh terms, both required stable at every lag:
- "linear": lambda-hat = alpha_F = alpha_tau = 0, the linear part alone. Under IMU noise |kappa2 eta2| > 1 on
  almost every step (issue 25), the tanh terms act as bounded relays and the linear part is what is left: its
  instability at long lag is the 4-6 Hz divergence of the 20-30 % vehicles;
- "small signal": the tanh terms at their slope kappa (alpha_F ||F_V|| + lambda-hat), lambda-hat = lambda(0):
  valid inside the boundary layer |eta| < 1 / kappa (the noise-free hover).
The caps (`lambda_caps`) are the largest lambda-hat keeping the small-signal regime stable at every lag
(attitude first with lambda-hat-1 = lambda1(0), then position with lambda-hat-2 at its cap), so the projection
cannot carry lambda-hat into an unstable loop.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from offboard.analysis.linearise import HoverLoop, linearise, with_motor_lag
from offboard.controllers.gains import AmriseGains
from offboard.sim.sensors import SensorConfig
from sitl_plant.vehicle.params import VehicleParams

LAG_POINTS = 5                 # lags linearised at, geometric over the range (ends included)
CHECK_LEVEL = 0.3              # the tuner's and the shipped files' level: the largest the comparison flies
CAP_HIGH = 20.0                # bisection range of the caps [m/s^3], [rad/s^3]
CAP_TOL = 0.005
LINEAR = dict(lambda1_0=0.0, lambda2_0=0.0, lambda1_min=0.0, lambda2_min=0.0, alpha_f=0.0, alpha_tau=0.0)


def motor_lag_range_s(nominal: VehicleParams, level: float) -> tuple[float, float]:
    """(shortest, longest) true motor lag tau_m = I_r / k_tau [s] of the vehicles at uncertainty `level`
    (sitl_plant.uncertainty: I_r and k_tau scaled by independent factors in [1 - level, 1 + level])."""
    tau = nominal.motor_time_constant_s
    return tau * (1.0 - level) / (1.0 + level), tau * (1.0 + level) / (1.0 - level)


def lag_grid_s(nominal: VehicleParams, level: float, points: int = LAG_POINTS) -> np.ndarray:
    lo, hi = motor_lag_range_s(nominal, level)
    return np.geomspace(lo, hi, points) if hi > lo else np.array([lo])


def worst_real(gains: AmriseGains, nominal: VehicleParams, lags_s, sensors: SensorConfig,
               control_dt: float = 2e-3) -> np.ndarray:
    """The largest real part of the continuous closed-loop poles [1/s] at each lag (> 0: unstable)."""
    return worst_real_grid(gains, nominal, lags_s, (1.0,), sensors, control_dt)[0]


def with_attitude_effectiveness(params: VehicleParams, ratio: float) -> VehicleParams:
    """`params` whose roll, pitch and yaw torque per unit of command give `ratio` times the angular acceleration
    (inertia divided by it): a vehicle whose rotors, arm or inertia differ from the nominal ones, as the attitude loop
    sees it. The hover point is unchanged, so the linearisation about it holds (`HoverLoop`)."""
    if not ratio > 0.0:
        raise ValueError(f"attitude effectiveness ratio must be > 0, got {ratio!r}")
    return dataclasses.replace(params, inertia_kg_m2=tuple(float(i) / ratio for i in params.inertia_kg_m2))


def worst_real_grid(gains: AmriseGains, nominal: VehicleParams, lags_s, ratios, sensors: SensorConfig,
                    control_dt: float = 2e-3) -> np.ndarray:
    """(len(ratios), len(lags_s)) largest pole real part [1/s] of the full loop at each attitude effectiveness ratio
    (`with_attitude_effectiveness`) and motor lag; row ratio = 1 is `worst_real`. Not part of the gate: the
    comparison's draws span 0.5-1.7 in that ratio at +-30 % (docs/control-law-choices.md section 14)."""
    loop = HoverLoop(gains.with_overrides(lambda1_max=math.inf, lambda2_max=math.inf), nominal,
                     control_dt=control_dt, sensors=sensors)
    true = [with_attitude_effectiveness(with_motor_lag(nominal, t), r) for r in ratios for t in lags_s]
    worst = np.array([lin.slowest.real for lin in linearise(loop, true)])
    return worst.reshape(len(ratios), len(lags_s))


@dataclass(frozen=True)
class LoopCheck:
    """The full-loop check of one gain set: the largest pole real part [1/s] per lag in each regime."""

    level: float
    lags_s: tuple[float, ...]
    delay_steps: int
    control_dt: float
    linear: tuple[float, ...]          # regime "linear"
    small_signal: tuple[float, ...]    # regime "small signal", lambda-hat = lambda(0)

    @property
    def ok(self) -> bool:
        return max(self.linear) < 0.0 and max(self.small_signal) < 0.0

    @property
    def setting(self) -> str:
        """What was checked: lag range, delay, control period."""
        return (f"motor lag {self.lags_s[0] * 1e3:.1f}-{self.lags_s[-1] * 1e3:.1f} ms (+-{self.level * 100:g} % "
                f"on I_r and k_tau, {len(self.lags_s)} lags), sensor delay {self.delay_steps} control period(s) "
                f"of {self.control_dt * 1e3:g} ms plus the zero-order hold")

    def message(self) -> str:
        def worst(values):
            i = int(np.argmax(values))
            return f"{values[i]:+.3g} 1/s at {self.lags_s[i] * 1e3:.1f} ms"
        verdict = "stable" if self.ok else "UNSTABLE"
        return (f"full loop linearised about hover, {self.setting}: {verdict}; largest pole real part: "
                f"linear part {worst(self.linear)}, small signal at lambda(0) {worst(self.small_signal)}")


def check_loop(gains: AmriseGains, nominal: VehicleParams, *, level: float, sensors: SensorConfig,
               control_dt: float = 2e-3, points: int = LAG_POINTS) -> LoopCheck:
    lags = lag_grid_s(nominal, level, points)
    lin = worst_real(gains.with_overrides(**LINEAR), nominal, lags, sensors, control_dt)
    small = worst_real(gains, nominal, lags, sensors, control_dt)
    return LoopCheck(level, tuple(map(float, lags)), sensors.delay_steps, control_dt, tuple(map(float, lin)),
                     tuple(map(float, small)))


def lambda_caps(gains: AmriseGains, nominal: VehicleParams, *, level: float, sensors: SensorConfig,
                control_dt: float = 2e-3, points: int = LAG_POINTS) -> tuple[float, float]:
    """(lambda1_max, lambda2_max): the largest lambda-hat (every axis) keeping the small-signal loop stable at
    every lag (module docstring), bisected to CAP_TOL in [0, CAP_HIGH]; -inf for a loop not stable even at 0."""
    lags = lag_grid_s(nominal, level, points)
    g = gains.with_overrides(lambda1_min=0.0, lambda2_min=0.0, lambda1_max=math.inf, lambda2_max=math.inf)

    def stable(**lam) -> bool:
        return bool(np.max(worst_real(g.with_overrides(**lam), nominal, lags, sensors, control_dt)) < 0.0)

    def largest(name: str, **fixed) -> float:
        if not stable(**{name: 0.0}, **fixed):
            return -math.inf
        lo, hi = 0.0, CAP_HIGH
        if stable(**{name: hi}, **fixed):
            return hi
        while hi - lo > CAP_TOL:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if stable(**{name: mid}, **fixed) else (lo, mid)
        return lo
    cap2 = largest("lambda2_0", lambda1_0=max(gains.lambda1_0))
    if not math.isfinite(cap2):
        return largest("lambda1_0", lambda2_0=0.0), cap2
    return largest("lambda1_0", lambda2_0=cap2), cap2
