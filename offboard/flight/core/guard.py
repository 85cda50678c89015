"""The divergence guard of the offboard app: stop the flight (Land) once the controller has lost the vehicle.

Checked at every control step on what the app knows (the telemetry estimate, the reference, the controller's
signals), so a divergence ends in a landing that is logged and reported instead of a flight that goes on
"tracking" a vehicle on its back (issue 9). Three limits, each a named option of `offboard fly` / `demo`
(`--guard-tilt-max`, `--guard-position-error-max`, `--guard-lambda-growth-max`; inf switches one off):

- tilt: the angle between the body z axis and the world's vertical. Normal flights stay within the controllers'
  own tilt limit (45 deg, MPC_TILTMAX_AIR's default in PX4); the paper's published gains climb the take-off's first
  metre, lose height once it turns sideways and tip over through 90 deg (over MAVLink, seed 1: 61 deg 4.06 s
  after the arming, 1.3 s into the sideways join). 60 deg catches that early.
- position error |p - p_d|, from the lift-off on (0.2 m above the first checked position): a vehicle short of
  thrust sits while the take-off reference climbs away from it. Measured before the take-off climbed straight up
  (WithTakeoff): seed 1 of paper_helix_10pct (true K_T -7 %, T/W 1.65) was 1.75 m behind its reference at the
  lift-off and then tracked at 1.7 cm; the shipped scenarios now stay within 0.3 m. Default 3 m. The reliability
  suite flies its link cases with 1 m (tests/test_reliability_link.py: beyond it a flight has diverged).
- lambda-hat growth (adaptive MRISE only, the controllers whose signals carry `lambda_hat_1` / `lambda_hat_2`): the
  largest lambda-hat over its start value. lambda-hat only grows while errors persist (eq. (lambda_hat), bounded by
  its leakage), so it measures how long the errors lasted more than how large they were. Measured (+-10 %
  uncertainty, 30 s): in-process below 1.3x on the paper's helix and 2.2x on the 0.5 g figure eight; over MAVLink
  below 2.3x in real time with sensor noise; 8x (lambda_hat_1) and 14x (lambda_hat_2) on seed 1 of
  paper_helix_10pct while its take-off still moved sideways on the ground (now 1.2x). Default 50x: a limit for
  adaptation that runs away, not for a hard take-off (the published gains reach 8x at their tip-over, which the
  tilt limit catches first).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from offboard.controllers.base import Estimate, Reference
from offboard.controllers.metrics import LIFTOFF_M

LAMBDA_SIGNALS = ("lambda_hat_1", "lambda_hat_2")
LAMBDA_EVERY = 10            # steps between two lambda-hat checks: signals() builds 20 arrays (7-9 us per call)


class GuardError(ValueError):
    """A guard limit is not a positive number (one line naming it)."""


@dataclass(frozen=True)
class GuardLimits:
    tilt_max_deg: float = 60.0               # [deg] body z from the vertical
    position_error_max_m: float = 3.0        # [m] |p - p_d|, world ENU
    lambda_growth_max: float = 50.0          # [1] max_i lambda_hat_i / lambda_hat_i(0)

    def __post_init__(self) -> None:
        for name in ("tilt_max_deg", "position_error_max_m", "lambda_growth_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value) or value <= 0:
                raise GuardError(f"guard: {name}: must be a number > 0 (inf: off), got {value!r}")
        if self.lambda_growth_max <= 1.0:
            raise GuardError(f"guard: lambda_growth_max: must be > 1 (lambda-hat starts at 1x), "
                             f"got {self.lambda_growth_max!r}")


class DivergenceGuard:
    """`check(t, est, ref, signals)` once per control step: None, or the one-line reason to land (then latched)."""

    def __init__(self, limits: GuardLimits = GuardLimits(), lambda_signals: tuple[str, ...] = LAMBDA_SIGNALS) -> None:
        """`lambda_signals`: the lambda-hats whose growth is watched. On the body-rate path (rates mode) the
        vehicle's rate loop makes the torque, so lambda_hat_2 (which scales only tau_Omega) adapts on attitude
        errors its torque never acts on and grows without harm (10x in 30 s of the lockstep helix, measured):
        the app watches lambda_hat_1 alone there."""
        self.limits = limits
        self._watched = lambda_signals
        self._cos_tilt_min = math.cos(math.radians(limits.tilt_max_deg)) if limits.tilt_max_deg < 180 else -math.inf
        self.reset()

    def reset(self) -> None:
        """A new flight: forget lambda-hat's start values (taken from the first check after the controller reset)
        and the take-off point."""
        self._lambda0: dict[str, np.ndarray] | None = None
        self._lambda_off = not math.isfinite(self.limits.lambda_growth_max)   # also set once no lambda-hat is seen
        self._k = 0
        self.tripped: str | None = None
        self._z0: float | None = None       # [m] ENU height of the first check (the vehicle at rest)
        self._lifted = False                # it has since climbed LIFTOFF_M above it

    def check(self, t: float, est: Estimate, ref: Reference,
              signals: Callable[[], Mapping[str, np.ndarray]]) -> str | None:
        """t [s] controller time; `signals` gives the watched lambda-hats by name (the controller's `lambda_hat`)."""
        if self.tripped is not None:
            return self.tripped
        q = est.q_enu_flu[0]
        cos_tilt = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])        # R[2, 2]: body z . world z
        if not cos_tilt >= self._cos_tilt_min:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt)))) if math.isfinite(cos_tilt) else math.nan
            return self._trip(f"tilt {tilt:.0f} deg > {self.limits.tilt_max_deg:g} deg", t)
        p, pd = est.p_enu[0], ref.p_enu
        err = math.sqrt((p[0] - pd[0]) ** 2 + (p[1] - pd[1]) ** 2 + (p[2] - pd[2]) ** 2)
        if not math.isfinite(err):
            return self._trip(f"position error {err} (not finite)", t)
        if not self._lifted:
            # Before the lift-off the position error is not checked: a vehicle short of thrust sits while the
            # take-off reference climbs away from it (a heavy vehicle, or a take-off given as one segment that
            # moves sideways). A tip-over there shows as tilt.
            self._z0 = p[2] if self._z0 is None else self._z0
            self._lifted = p[2] - self._z0 > LIFTOFF_M
        if err > self.limits.position_error_max_m and self._lifted:
            return self._trip(f"position error {err:.2f} m > {self.limits.position_error_max_m:g} m", t)
        if not self._lambda_off and self._k % LAMBDA_EVERY == 0:
            reason = self._lambda_check(signals())
            if reason:
                return self._trip(reason, t)
        self._k += 1
        return None

    def _lambda_check(self, sig: Mapping[str, np.ndarray]) -> str | None:
        if self._lambda0 is None:
            present = [name for name in self._watched if name in sig]
            if not present:
                self._lambda_off = True              # not an adaptive controller: nothing to watch
                return None
            self._lambda0 = {name: np.maximum(np.abs(np.asarray(sig[name], dtype=float).ravel()), 1e-9)
                             for name in present}
            return None
        for name, start in self._lambda0.items():
            growth = np.abs(np.asarray(sig[name], dtype=float).ravel()) / start
            worst = int(np.argmax(growth))
            if not growth[worst] <= self.limits.lambda_growth_max:
                return (f"{name}[{worst}] grew {growth[worst]:.1f}x its start value "
                        f"(> {self.limits.lambda_growth_max:g}x): the adaptation runs away")
        return None

    def _trip(self, what: str, t: float) -> str:
        self.tripped = f"divergence guard: {what} at t = {t:.2f} s"
        return self.tripped
