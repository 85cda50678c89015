"""The outcome judge: was the flight really flown? Pure logic on the telemetry estimate (issue 17, item 3).

A flight is complete only when the vehicle lifted off, stayed in the air from the lift-off to the landing phase
(no ground contact while the reference was above the ground) and touched down in the landing phase slower than
TOUCHDOWN_SPEED_MAX_M_S. What "on the ground" looks like in telemetry: the plant projects a vehicle that reached
z <= 0 back onto z = 0 with zero velocity (inelastic contact, `sitl_plant.model._ground_project`), so its
ODOMETRY shows the height above the start falling to 0 and the descent speed dropping to 0 within one sample; the
speed just before that sample is the impact speed. The ground is where the vehicle stood when the flight started.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.controllers.metrics import GROUND_CONTACT_M, LIFTOFF_M
from offboard.flight.core.sequencer import Phase

# The fastest touchdown still called a landing [m/s]. PX4's Land mode descends at MPC_LAND_SPEED (0.7 m/s by
# default) and its land detector expects a vertical speed below LNDMC_Z_VEL_MAX (0.5 m/s ... MPC_LAND_SPEED * 1.2)
# at contact; the shipped demo (0.70 m/s) and every shipped scenario (0.67-0.73 m/s) touch down at it
# (docs/offboard-app.md, "Honest outcomes"). 1.5 m/s is twice that: a landing gear takes it, a vehicle falling
# out of the sky (3.1 m/s in paper_gains_as_published, 5.45-6.1 m/s in issue 17's ground strikes) does not.
TOUCHDOWN_SPEED_MAX_M_S = 1.5
# A real vehicle's height estimate drifts by decimetres, so its touchdown may never come within GROUND_CONTACT_M of
# the start: then the land detector's ON_GROUND is the touchdown, and its speed the descent of the last sample that
# still moved down faster than this [m/s] (a vehicle at rest reads a few cm/s of noise).
MOVING_DOWN_M_S = 0.1
_AIR_PHASES = (Phase.TAKEOFF, Phase.TRACK)
_LANDING_PHASES = (Phase.LAND, Phase.DISARM, Phase.DONE)


@dataclass(frozen=True)
class Contact:
    t_s: float                  # flight time of the first sample on the ground [s]
    speed_m_s: float            # descent speed just before it [m/s]
    phase: Phase


class OutcomeJudge:
    """Feed `observe` once per control step (every phase from the take-off on), then ask `verdict()`."""

    def __init__(self, ground_z_enu: float) -> None:
        self.ground_z_enu = ground_z_enu
        self.max_height_m = -math.inf
        self.lifted = False
        self.controlled = False         # a TAKEOFF or TRACK sample was seen: the vehicle was meant to fly
        self.armed_seen = False
        self.contact: Contact | None = None      # ground contact between lift-off and the landing phase
        self.touchdown: Contact | None = None    # the touchdown of the landing phase
        self.last_height_m = math.nan
        self._descent_m_s = 0.0                  # descent speed of the last sample above the ground [m/s]
        self._moving_m_s = 0.0                   # of the last sample moving down faster than MOVING_DOWN_M_S
        self._t0: float | None = None

    def observe(self, phase: Phase, t_s: float, z_enu: float, vz_enu: float, armed: bool,
                ref_z_enu: float | None = None, landed: bool = False) -> None:
        """One sample at flight time t_s [s]: height z_enu [m] and vertical speed vz_enu [m/s] (ENU, up),
        `ref_z_enu` the reference's height when the controller ran, `landed` the land detector's ON_GROUND."""
        air, landing = phase in _AIR_PHASES, phase in _LANDING_PHASES
        if not (air or landing):
            return
        if air and self._t0 is None:
            self._t0 = t_s
        self.controlled |= air
        self.armed_seen |= armed
        h = z_enu - self.ground_z_enu
        self.last_height_m = h
        self.max_height_m = max(self.max_height_m, h)
        if -vz_enu > MOVING_DOWN_M_S:
            self._moving_m_s = -vz_enu
        if h > GROUND_CONTACT_M:
            self.lifted |= h > LIFTOFF_M
            self._descent_m_s = max(0.0, -vz_enu)
            if landing and landed and self.lifted and self.touchdown is None:
                self.touchdown = Contact(t_s, self._moving_m_s, phase)
            return
        if not self.lifted:
            return
        hit = Contact(t_s, max(self._descent_m_s, -vz_enu), phase)
        wanted_up = ref_z_enu is None or ref_z_enu - self.ground_z_enu > LIFTOFF_M
        if air and self.contact is None and wanted_up:
            self.contact = hit
        elif landing and self.touchdown is None:
            self.touchdown = hit

    def verdict(self) -> str | None:
        """None for a complete flight (or one never meant to fly), else the one line saying what happened."""
        if not self.controlled:
            return None
        if self.contact is not None:
            c = self.contact
            return (f"ground contact at t = {c.t_s - self._t0:.1f} s (in the {c.phase.value}), "
                    f"{c.speed_m_s:.1f} m/s")
        if not self.lifted:
            why = "" if self.armed_seen else "; the vehicle never reported itself armed"
            return (f"never took off: at most {max(self.max_height_m, 0.0):.2f} m above the start "
                    f"(lift-off is {LIFTOFF_M:g} m){why}")
        if self.touchdown is None:
            return (f"no touchdown seen: the flight ended {self.last_height_m:.2f} m above the start")
        if self.touchdown.speed_m_s > TOUCHDOWN_SPEED_MAX_M_S:
            return (f"hard landing: {self.touchdown.speed_m_s:.2f} m/s at touchdown (t = "
                    f"{self.touchdown.t_s - self._t0:.1f} s; limit {TOUCHDOWN_SPEED_MAX_M_S:g} m/s)")
        return None

    @property
    def struck(self) -> bool:
        """The vehicle hit the ground: a contact before the landing phase, or a touchdown above the limit."""
        return self.contact is not None or (self.touchdown is not None
                                            and self.touchdown.speed_m_s > TOUCHDOWN_SPEED_MAX_M_S)

    @property
    def touchdown_speed_m_s(self) -> float:
        return self.touchdown.speed_m_s if self.touchdown is not None else math.nan
