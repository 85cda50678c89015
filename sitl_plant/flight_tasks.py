"""The plant's own flight modes (PX4's flight tasks and navigator, much reduced): setpoints for Hold, Position,
Land and Takeoff from the vehicle state (pure, world ENU).

- Hold (AUTO.LOITER) and Position (POSCTL with centred sticks): hold the position and yaw the vehicle had when
  the mode was entered; on the ground (landed) the motors idle, as PX4 does in an auto mode before take-off.
- Land (AUTO.LAND): hold x, y and yaw and descend at PX4 v1.13's speed profile (FlightTaskAuto:
  `math::gradual(height, MPC_LAND_ALT2, MPC_LAND_ALT1, MPC_LAND_SPEED, MPC_Z_VEL_MAX_DN)`: MPC_LAND_SPEED below
  MPC_LAND_ALT2, the auto descent speed above MPC_LAND_ALT1, linear in between; height above the ground z = 0);
  idle once the land detector says landed.
- Takeoff (AUTO.TAKEOFF): climb at MPC_TKO_SPEED to the takeoff altitude above home (MIS_TAKEOFF_ALT or
  NAV_TAKEOFF's param7), then report done; the commander then switches to Hold (the navigator's loiter).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mavlink_bridge.px4 import Px4Mode
from sitl_plant.onboard import IDLE, POSITION, SP_P, SP_V, SP_YAW, empty_setpoint
from sitl_plant.vehicle.rotations import yaw_from_quat

TAKEOFF_ACCEPTANCE_M = 0.1       # altitude error at which the takeoff counts as done
TAKEOFF_SLOWDOWN_M = 0.3         # below the target: switch from the climb speed to the position loop




@dataclass
class FlightTasks:
    land_speed_m_s: float                      # MPC_LAND_SPEED, below land_alt2_m
    descent_speed_m_s: float                   # MPC_Z_VEL_MAX_DN, above land_alt1_m
    land_alt1_m: float                         # MPC_LAND_ALT1
    land_alt2_m: float                         # MPC_LAND_ALT2
    takeoff_speed_m_s: float
    takeoff_altitude_m: float                  # above home (z = 0 ENU); NAV_TAKEOFF may override it
    _mode: Px4Mode | None = None
    _entry_p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _entry_yaw: float = 0.0

    def setpoint(self, mode: Px4Mode, x: np.ndarray, landed: bool) -> tuple[int, np.ndarray, bool]:
        """(onboard control mode, setpoint vector, takeoff done) for an armed vehicle in `mode` (not OFFBOARD)."""
        if mode is not self._mode:
            after_takeoff = self._mode is Px4Mode.AUTO_TAKEOFF and mode is Px4Mode.AUTO_LOITER
            self._mode = mode
            if after_takeoff:
                # PX4's Loiter holds the take-off waypoint, not where the climb was declared done (0.1 m short and
                # still rising): holding the latter left the vehicle at 2.38 m of 2.5 m.
                self._entry_p = np.array([self._entry_p[0], self._entry_p[1], self.takeoff_altitude_m])
            else:
                self._entry_p = x[0:3].copy()
                self._entry_yaw = float(yaw_from_quat(x[6:10]))
        sp = empty_setpoint()
        sp[SP_YAW] = self._entry_yaw
        if mode is Px4Mode.AUTO_TAKEOFF:
            z = x[2]
            sp[SP_P] = (self._entry_p[0], self._entry_p[1], self.takeoff_altitude_m)
            if self.takeoff_altitude_m - z > TAKEOFF_SLOWDOWN_M:
                sp[SP_P.start + 2] = math.nan
                sp[SP_V] = (math.nan, math.nan, self.takeoff_speed_m_s)
            return POSITION, sp, abs(self.takeoff_altitude_m - z) < TAKEOFF_ACCEPTANCE_M
        if landed:
            return IDLE, sp, False
        if mode is Px4Mode.AUTO_LAND:
            sp[SP_P] = (self._entry_p[0], self._entry_p[1], math.nan)
            sp[SP_V] = (math.nan, math.nan, -self.land_speed(x[2]))
            return POSITION, sp, False
        sp[SP_P] = self._entry_p                # Hold, Position
        return POSITION, sp, False

    def land_speed(self, height_m: float) -> float:
        """Descent speed [m/s] at a height above the ground (PX4 math::gradual)."""
        lo, hi = self.land_alt2_m, self.land_alt1_m
        if height_m <= lo or hi <= lo:
            return self.land_speed_m_s
        if height_m >= hi:
            return max(self.descent_speed_m_s, self.land_speed_m_s)
        f = (height_m - lo) / (hi - lo)
        return self.land_speed_m_s + f * (max(self.descent_speed_m_s, self.land_speed_m_s) - self.land_speed_m_s)

    def forget(self) -> None:
        """Take the entry state afresh at the next call (after OFFBOARD or a disarm)."""
        self._mode = None
