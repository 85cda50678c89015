"""A land detector for the plant (pure): landed after resting on the ground for a while, airborne at once.

PX4's MulticopterLandDetector infers ground contact from low thrust and no vertical motion, then waits
LNDMC_TRIG_TIME (0.3 s in v1.13's land_detector_params) of "maybe landed" before saying landed. The plant knows
its ground contact exactly (`Plant.on_ground`), so only the hysteresis is kept; leaving the ground is reported
at once (PX4 reports take-off within a few samples of lift-off).
"""
from __future__ import annotations

from dataclasses import dataclass

LNDMC_TRIG_TIME_S = 0.3


@dataclass
class LandDetector:
    trigger_time_s: float = LNDMC_TRIG_TIME_S
    landed: bool = True               # PX4 boots landed
    _ground_since: float | None = None

    def update(self, t: float, on_ground: bool) -> bool:
        """The verdict at time t [s] given the ground contact now."""
        if not on_ground:
            self._ground_since, self.landed = None, False
            return False
        if self._ground_since is None:
            self._ground_since = t
        if t - self._ground_since >= self.trigger_time_s:
            self.landed = True
        return self.landed
