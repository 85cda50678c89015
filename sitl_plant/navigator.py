"""PX4's navigator for the plant, much reduced (pure, world ENU): Mission, Return (RTL) and the go-to
(DO_REPOSITION, flown in Hold), as position + velocity setpoints for the on-board position loop.

What PX4 does and the plant does the same way (navigator/mission.cpp, mission_block.cpp, rtl.cpp, loiter.cpp;
parameter names and defaults are PX4 v1.14's):

- Setpoints follow a straight line from where the vehicle is to the target at MPC_XY_CRUISE horizontally
  (a DO_CHANGE_SPEED item or command, or DO_REPOSITION's param1, changes it), MPC_Z_V_AUTO_UP / _DN
  vertically, accelerating and braking at MPC_ACC_HOR / MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX: a moving reference
  point (position and velocity feed-forward), PX4's trajectory generator reduced to acceleration limits (no
  jerk limit, no corner smoothing). The vehicle yaws towards a waypoint more than 1 m away (MPC_YAW_MODE 0),
  or to the item's yaw when it gives one.
- Mission items: NAV_WAYPOINT (param1 hold [s], param2 acceptance radius [m], param4 yaw [deg]), NAV_TAKEOFF,
  NAV_LOITER_TIME (param1 [s]), NAV_LOITER_UNLIM, NAV_LAND (fly to its position at the current altitude,
  then descend at the Land mode's speed), NAV_RETURN_TO_LAUNCH (Return from there), DO_CHANGE_SPEED
  (param2 [m/s]), DO_LAND_START (a marker); the other DO_ items PX4 takes (camera, gimbal, ...) are passed
  over (the plant has no payload). An item is reached within its acceptance radius horizontally (NAV_ACC_RAD
  when param2 is 0) and NAV_MC_ALT_RAD vertically, then after its hold time; a takeoff when its altitude is
  within NAV_MC_ALT_RAD. A vehicle on the ground whose current item is not a takeoff first climbs to that
  item's altitude (at least MIS_TAKEOFF_ALT) where it stands, as PX4 inserts a takeoff.
- MISSION_ITEM_REACHED once per reached item, MISSION_CURRENT (seq, total, mission_state) on every change
  of the current item or state; after the last item PX4 holds there (mission_state COMPLETE) or, after a land
  item, is on the ground. Resume: leaving Mission and coming back continues at the current item; an upload,
  MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT and a landing after the mission was complete restart it at the
  item given (0).
- Return (RTL_TYPE 0): on the ground, "Already landed, not executing RTL"; else climb to RTL_RETURN_ALT above
  home where it is (or keep a higher altitude), fly home, descend to RTL_DESCEND_ALT (not above the return
  altitude), wait RTL_LAND_DELAY (< 0: stay there), then land at home. The commander disarms after the landing
  (COM_DISARM_LAND).
- Go-to (DO_REPOSITION): in Hold, fly to the position (lat/lon/alt AMSL, each NaN = keep) at param1 speed when
  > 0, then hold there. Only while armed and in the air, as PX4's navigator (a landed vehicle keeps holding).

Deliberate differences: no RTL cone, no rally points as return destinations, no mission feasibility checks
beyond the item validation of `sitl_plant.missions` (distance to home, first-waypoint distance).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

# MAV_CMD ids the navigator flies (pymavlink's common dialect has the same numbers)
NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH = 16, 17, 19, 20
NAV_LAND, NAV_TAKEOFF, NAV_DELAY = 21, 22, 93
DO_CHANGE_SPEED, DO_LAND_START, DO_JUMP = 178, 189, 177
POSITION_ITEMS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})

# MISSION_STATE (MISSION_CURRENT.mission_state)
STATE_NO_MISSION, STATE_NOT_STARTED, STATE_ACTIVE, STATE_PAUSED, STATE_COMPLETE = 1, 2, 3, 4, 5

EARTH_RADIUS_M = 6371000.0          # PX4 CONSTANTS_RADIUS_OF_EARTH, as sitl_plant.telemetry projects
YAW_TOWARDS_MIN_DIST_M = 1.0        # closer than this to the target the yaw is held (no spinning on the spot)
NAV_EPSILON_POSITION_M = 0.001      # PX4 mission_block.h: an acceptance radius below this means "default"


def _param(name: str, default: float):
    """A NavParams field that is the PX4 parameter `name` (its ParamStore name)."""
    return field(default=default, metadata={"param": name})


@dataclass
class NavParams:
    """The navigator's PX4 parameters, PX4 v1.14's defaults (the field's `param` metadata: its ParamStore name)."""

    acc_rad_m: float = _param("NAV_ACC_RAD", 10.0)
    mc_alt_rad_m: float = _param("NAV_MC_ALT_RAD", 0.8)
    xy_cruise_m_s: float = _param("MPC_XY_CRUISE", 5.0)
    z_v_auto_up_m_s: float = _param("MPC_Z_V_AUTO_UP", 3.0)
    z_v_auto_dn_m_s: float = _param("MPC_Z_V_AUTO_DN", 1.5)
    acc_hor_m_s2: float = _param("MPC_ACC_HOR", 3.0)
    acc_up_m_s2: float = _param("MPC_ACC_UP_MAX", 4.0)
    acc_down_m_s2: float = _param("MPC_ACC_DOWN_MAX", 3.0)
    takeoff_speed_m_s: float = _param("MPC_TKO_SPEED", 1.5)
    takeoff_alt_m: float = _param("MIS_TAKEOFF_ALT", 2.5)
    rtl_return_alt_m: float = _param("RTL_RETURN_ALT", 60.0)
    rtl_descend_alt_m: float = _param("RTL_DESCEND_ALT", 30.0)
    rtl_land_delay_s: float = _param("RTL_LAND_DELAY", 0.0)


PARAM_NAMES = {f.name: f.metadata["param"] for f in fields(NavParams)}


def nav_params(values: dict[str, float]) -> NavParams:
    """NavParams from the plant's parameter values (sitl_plant.params_protocol)."""
    return NavParams(**{f: float(values[name]) for f, name in PARAM_NAMES.items()})


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def local_from_global(home: Home, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(east, north) [m] of a latitude/longitude around home: PX4's map_projection_project (azimuthal
    equidistant), the inverse of sitl_plant.telemetry.global_position."""
    lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_d_lon = math.cos(lon - lon0)
    arg = min(1.0, max(-1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return east, north


def _global_frame(frame: int) -> bool:
    """x/y are latitude/longitude: MAV_FRAME_GLOBAL(_INT), _RELATIVE_ALT(_INT), _TERRAIN_ALT(_INT)."""
    return frame in (0, 3, 10, 5, 6, 11)


def _amsl_frame(frame: int) -> bool:
    """z is AMSL: MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT (the others are relative to home)."""
    return frame in (0, 5)


def yaw_enu_from_heading_deg(heading_deg: float) -> float:
    """A MAVLink heading [deg] (clockwise from north) as an ENU yaw [rad] (counter-clockwise from east)."""
    return math.pi / 2 - math.radians(heading_deg)


class Reference:
    """The moving reference point the on-board position loop follows: p [m] and v [m/s] (ENU), straight towards
    a target under speed and acceleration limits, never past it."""

    def __init__(self) -> None:
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.a = np.zeros(3)             # the acceleration of the last step [m/s^2] (feed-forward)

    def reset(self, x: np.ndarray) -> None:
        """Start from the vehicle's position and velocity (smooth hand-over from any mode)."""
        self.p[:] = x[0:3]
        self.v[:] = x[3:6]
        self.a[:] = 0.0

    def at(self, target: np.ndarray) -> bool:
        return bool(np.all(np.abs(self.p - target) < 1e-6)) and not self.v.any()

    def track(self, target: np.ndarray, dt: float, p: NavParams, speed_xy: float, speed_up: float) -> None:
        if not np.isfinite(self.p).all():
            self.p[~np.isfinite(self.p)] = target[~np.isfinite(self.p)]
        d = target - self.p
        dist_xy = math.hypot(d[0], d[1])
        v_des = np.zeros(3)
        if dist_xy > 1e-9:
            v_des[0:2] = d[0:2] / dist_xy * min(speed_xy, math.sqrt(2.0 * p.acc_hor_m_s2 * dist_xy))
        if abs(d[2]) > 1e-9:
            up = d[2] > 0
            limit = speed_up if up else p.z_v_auto_dn_m_s
            acc = p.acc_up_m_s2 if up else p.acc_down_m_s2
            v_des[2] = math.copysign(min(limit, math.sqrt(2.0 * acc * abs(d[2]))), d[2])
        dv = v_des - self.v
        dv_xy, max_xy = math.hypot(dv[0], dv[1]), p.acc_hor_m_s2 * dt
        if dv_xy > max_xy:
            dv[0:2] *= max_xy / dv_xy
        max_z = (p.acc_up_m_s2 if dv[2] > 0 else p.acc_down_m_s2) * dt
        dv[2] = min(max(dv[2], -max_z), max_z)
        self.v += dv
        self.a[:] = dv / dt
        for axes in (slice(0, 2), slice(2, 3)):
            step = self.v[axes] * dt
            remaining = float(np.linalg.norm(d[axes]))
            if float(np.linalg.norm(step)) >= remaining or remaining < 1e-6:
                self.p[axes], self.v[axes], self.a[axes] = target[axes], 0.0, 0.0
            else:
                self.p[axes] += step


class Navigator:
    """Mission, Return and the go-to, for a commander that is in one of them.

    `step(kind, x, landed, dt)` (kind "mission", "rtl" or "goto") advances one control tick and says whether
    the vehicle flies (False: it is on the ground and stays there, motors idle); `setpoint()` is then the
    position (z NaN while descending on velocity alone), velocity and yaw to fly. `outbox` collects what the
    ground station is told: ("current", seq, total, state), ("reached", seq), ("text", severity, text), and
    ("rtl",) when a mission's RETURN_TO_LAUNCH item hands over to Return."""

    def __init__(self, params: NavParams, home: Home, land_speed) -> None:
        self.params, self.home, self.land_speed = params, home, land_speed
        self.items: list = []                  # sitl_plant.missions.Item, the mission in use
        self.current = 0
        self.state = STATE_NO_MISSION
        self.outbox: list = []
        self.ref = Reference()
        self.yaw = 0.0
        self._kind: str | None = None          # what step() last flew; another kind enters afresh
        self._phase = ""
        self._t = 0.0
        self._reached_t: float | None = None
        self._speed_xy: float | None = None    # DO_CHANGE_SPEED [m/s]; None: MPC_XY_CRUISE
        self._climb: np.ndarray | None = None  # the take-off point (ENU) a mission climbs to first
        self._land_xy: np.ndarray | None = None
        self._repo: np.ndarray | None = None   # the go-to target (ENU)
        self._repo_speed: float | None = None
        self._repo_yaw: float | None = None
        self._repo_fresh = False
        self._rtl_alt = self._descend_alt = 0.0
        self._hold_t = 0.0
        self._item_yaw: float | None = None
        self._last_target: np.ndarray | None = None    # the last position item reached (the mission's loiter)

    # --- the mission list --------------------------------------------------------------------------------------
    def set_mission(self, items: list) -> None:
        """A new mission (an upload or a clear): it starts at its first item."""
        self.items = list(items)
        self.current, self._speed_xy, self._reached_t, self._last_target = 0, None, None, None
        self._restart_mission()
        self._set_state(STATE_NOT_STARTED if self.valid else STATE_NO_MISSION, force=True)

    @property
    def valid(self) -> bool:
        """Something to fly: at least one position or return item (PX4 refuses Mission without a valid one)."""
        return any(it.command in POSITION_ITEMS or it.command == NAV_RETURN_TO_LAUNCH for it in self.items)

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT / MISSION_START's first item: go on from `seq`."""
        if not 0 <= seq < len(self.items):
            return False
        self.current, self._reached_t = seq, None
        self._restart_mission()
        state = STATE_NOT_STARTED if self.state in (STATE_COMPLETE, STATE_NO_MISSION) else self.state
        self._set_state(state, force=True)
        return True

    def set_speed(self, speed_m_s: float | None) -> None:
        """DO_CHANGE_SPEED as a command: the horizontal speed [m/s] from now on (None: MPC_XY_CRUISE)."""
        self._speed_xy = speed_m_s
        self._repo_speed = speed_m_s if self._repo is not None else self._repo_speed

    def activate(self) -> None:
        """The vehicle is armed in Mission: the mission is ACTIVE (unless there is none or it is complete)."""
        if self.valid and self.state not in (STATE_COMPLETE, STATE_ACTIVE):
            self._set_state(STATE_ACTIVE)

    def land_start_index(self) -> int | None:
        """The DO_LAND_START marker's index (MAV_CMD_DO_LAND_START continues the mission there), or None."""
        return next((i for i, it in enumerate(self.items) if it.command == DO_LAND_START), None)

    def on_disarm(self) -> None:
        """PX4 resets a completed mission once the vehicle is down and disarmed; a go-to ends."""
        if self.state == STATE_COMPLETE:
            self.current = 0
            self._set_state(STATE_NOT_STARTED, force=True)
        self._repo = None

    def status(self) -> tuple[int, int, int]:
        """(seq, total, mission_state) for MISSION_CURRENT."""
        return self.current, len(self.items), self.state

    def _restart_mission(self) -> None:
        if self._kind == "mission":
            self._kind = None                  # enter the mission afresh at the next step

    def _set_state(self, state: int, force: bool = False) -> None:
        if state != self.state or force:
            self.state = state
            self.outbox.append(("current", self.current, len(self.items), state))

    # --- the go-to ---------------------------------------------------------------------------------------------
    def reposition(self, x: np.ndarray, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_m_s: float,
                   yaw_ned_rad: float) -> None:
        """DO_REPOSITION, the commander now in Hold: NaN fields keep the current value."""
        target = x[0:3].copy()
        if math.isfinite(lat_deg) and math.isfinite(lon_deg):
            target[0], target[1] = local_from_global(self.home, lat_deg, lon_deg)
        if math.isfinite(alt_amsl_m):
            target[2] = alt_amsl_m - self.home.alt_amsl_m
        self._repo = target
        self._repo_speed = speed_m_s if math.isfinite(speed_m_s) and speed_m_s > 0 else None
        self._repo_yaw = math.pi / 2 - yaw_ned_rad if math.isfinite(yaw_ned_rad) else None
        self._repo_fresh = True
        if self._kind == "goto":
            self._kind = None

    @property
    def rtl_landing(self) -> bool:
        """Return is in its final descent (EXTENDED_SYS_STATE: LANDING)."""
        return self._kind == "rtl" and self._phase in ("land", "landed")

    @property
    def has_goto(self) -> bool:
        return self._repo is not None

    def mode_changed(self) -> None:
        """The commander's mode changed: a go-to lasts only as long as the Hold it was flown in."""
        if not self._repo_fresh:
            self._repo = None
        self._repo_fresh = False

    # --- one control tick --------------------------------------------------------------------------------------
    def step(self, kind: str, x: np.ndarray, landed: bool, dt: float) -> bool:
        self._t += dt
        self._dt = dt
        if kind != self._kind:
            self._kind = kind
            self._enter(kind, x, landed)
        return {"mission": self._step_mission, "rtl": self._step_rtl, "goto": self._step_goto}[kind](x, landed)

    def setpoint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Position [m], velocity [m/s], acceleration [m/s^2] (world ENU; NaN: not set) and yaw ENU [rad]."""
        return self.ref.p, self.ref.v, self.ref.a, self.yaw

    def _enter(self, kind: str, x: np.ndarray, landed: bool) -> None:
        self.ref.reset(x)
        self.yaw = _yaw_of(x)
        self._reached_t, self._climb, self._land_xy = None, None, None
        self._repo_fresh = False
        if kind == "mission":
            self._phase = "item"
            if self.valid and self.state != STATE_COMPLETE:
                self._set_state(STATE_ACTIVE)
        elif kind == "rtl":
            if landed:
                self._phase = "landed"
                self.outbox.append(("text", 6, "RTL: Already landed, not executing RTL"))
                return
            self._phase = "climb"
            self._climb = np.array([x[0], x[1], max(float(x[2]), self.params.rtl_return_alt_m)])
            self._rtl_alt = float(self._climb[2])
            self._descend_alt = min(self.params.rtl_descend_alt_m, self._rtl_alt)
            self.outbox.append(("text", 6, f"RTL: start return at {self._rtl_alt + self.home.alt_amsl_m:.0f} m "
                                           f"({self._rtl_alt:.0f} m above destination)"))

    # --- go-to -------------------------------------------------------------------------------------------------
    def _step_goto(self, x, landed) -> bool:
        if landed:
            return False                          # PX4: a landed vehicle does not reposition
        self._fly_to(self._repo, x, self._repo_speed, yaw=self._repo_yaw)
        return True

    # --- Return ------------------------------------------------------------------------------------------------
    def _step_rtl(self, x, landed) -> bool:
        p, z = self.params, float(x[2])
        if self._phase == "landed":
            return False
        if self._phase == "climb":
            if not (self.ref.at(self._climb) and abs(z - self._rtl_alt) <= p.mc_alt_rad_m):
                self._fly_to(self._climb, x, None, keep_yaw=True)
                return True
            self._phase = "return"
        if self._phase == "return":
            target = np.array([0.0, 0.0, self._rtl_alt])
            if not (self.ref.at(target) and math.hypot(x[0], x[1]) <= p.acc_rad_m):
                self._fly_to(target, x, None)
                return True
            self._phase = "descend"
        if self._phase == "descend":
            target = np.array([0.0, 0.0, self._descend_alt])
            if not (self.ref.at(target) and abs(z - self._descend_alt) <= p.mc_alt_rad_m):
                self._fly_to(target, x, None, keep_yaw=True)
                return True
            self._phase, self._hold_t = "loiter", self._t
        if self._phase == "loiter":
            if p.rtl_land_delay_s < 0 or self._t - self._hold_t < p.rtl_land_delay_s:
                self._fly_to(np.array([0.0, 0.0, self._descend_alt]), x, None, keep_yaw=True)
                return True
            self._phase = "land"
            self.outbox.append(("text", 6, "RTL: land at destination"))
        if landed:
            self._phase = "landed"
        return self._descend(np.zeros(2), x, landed)

    # --- Mission -----------------------------------------------------------------------------------------------
    def _step_mission(self, x, landed) -> bool:
        if self.state in (STATE_COMPLETE, STATE_NO_MISSION):
            if landed:
                return False
            self._hold(x)                         # PX4 loiters where the mission ended
            return True
        for _ in range(len(self.items) + 1):      # DO items are passed in the same tick
            it = self.items[self.current]
            if it.command in POSITION_ITEMS:
                return self._fly_item(it, x, landed)
            if it.command == NAV_RETURN_TO_LAUNCH:
                self._item_reached()
                self._advance()
                self.outbox.append(("rtl",))
                self._hold(x)
                return not landed
            if it.command == DO_CHANGE_SPEED and math.isfinite(it.params[1]) and it.params[1] > 0:
                self._speed_xy = float(it.params[1])
            self._item_reached()
            if not self._advance():
                break
        if landed:
            return False
        self._hold(x)
        return True

    def _fly_item(self, it, x, landed) -> bool:
        p = self.params
        target = self._item_target(it, x)
        here = it.x == 0 and it.y == 0
        if self._phase == "item" and (it.command == NAV_TAKEOFF or (landed and it.command != NAV_LAND)):
            self._phase = "climb"                 # PX4 climbs first from the ground (a takeoff item, or inserted)
            xy = target[0:2] if it.command == NAV_TAKEOFF and not here else x[0:2]
            alt = target[2] if it.command == NAV_TAKEOFF else max(target[2], p.takeoff_alt_m)
            self._climb = np.array([xy[0], xy[1], max(alt, p.takeoff_alt_m if landed else alt)])
            self.ref.reset(x)
        if self._phase == "climb":
            self._fly_to(self._climb, x, None, keep_yaw=True, speed_up=p.takeoff_speed_m_s)
            if self.ref.at(self._climb) and abs(float(x[2]) - self._climb[2]) <= p.mc_alt_rad_m:
                self._phase = "item"
                if it.command == NAV_TAKEOFF:
                    self._item_reached()
                    self._advance()
            return True
        if it.command == NAV_LAND:
            if self._phase == "item":
                self._phase, self._land_xy = "land-approach", (x[0:2].copy() if here else target[0:2].copy())
                self._land_alt = float(self.ref.p[2]) if math.isfinite(self.ref.p[2]) else float(x[2])
            if self._phase == "land-approach":
                goal = np.array([self._land_xy[0], self._land_xy[1], self._land_alt])
                if not (self.ref.at(goal) and math.hypot(x[0] - goal[0], x[1] - goal[1]) <= p.acc_rad_m):
                    self._fly_to(goal, x, None)
                    return True
                self._phase = "land"
            fly = self._descend(self._land_xy, x, landed)
            if landed:
                self._item_reached()
                self._advance()
            return fly
        self._fly_to(target, x, self._speed_xy)
        radius = it.params[1] if it.command == NAV_WAYPOINT and it.params[1] >= NAV_EPSILON_POSITION_M \
            else p.acc_rad_m
        if (self._reached_t is None and math.hypot(x[0] - target[0], x[1] - target[1]) <= radius
                and abs(float(x[2]) - target[2]) <= p.mc_alt_rad_m):
            self._reached_t = self._t
        if self._reached_t is None or it.command == NAV_LOITER_UNLIM:
            return True
        hold = it.params[0] if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME) and math.isfinite(it.params[0]) else 0.0
        if self._t - self._reached_t >= max(0.0, hold):
            self._item_reached()
            self._advance()
        return True

    def _item_reached(self) -> None:
        self.outbox.append(("reached", self.current))
        self._reached_t = None

    def _advance(self) -> bool:
        """On to the next item; False (the state COMPLETE) after the last one."""
        self._phase = "item"
        it = self.items[self.current]
        self._last_target = self._target_of(it) if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_TAKEOFF) else None
        if self.current + 1 >= len(self.items):
            self._set_state(STATE_COMPLETE)
            self.outbox.append(("text", 6, "Mission finished"))
            return False
        self.current += 1
        self.outbox.append(("current", self.current, len(self.items), self.state))
        return True

    def _target_of(self, it) -> np.ndarray:
        """Where a position item is, when it gives a position (the climb point for a takeoff without one)."""
        if it.command == NAV_TAKEOFF and self._climb is not None:
            return self._climb.copy()
        return self._item_target(it, self.ref.p if np.isfinite(self.ref.p).all() else np.zeros(3))

    def _item_target(self, it, x) -> np.ndarray:
        """The item's position, world ENU [m] relative to home (where the vehicle is for missing coordinates);
        sets the item's yaw (param4 [deg], NaN: towards the target)."""
        target = np.array(x[0:3], dtype=float)
        if _global_frame(it.frame) and not (it.x == 0 and it.y == 0):
            target[0], target[1] = local_from_global(self.home, it.x * 1e-7, it.y * 1e-7)
        if math.isfinite(it.z):
            target[2] = it.z - self.home.alt_amsl_m if _amsl_frame(it.frame) else it.z
        yaw = it.params[3]
        self._item_yaw = yaw_enu_from_heading_deg(yaw) if math.isfinite(yaw) else None
        return target

    # --- shared pieces -----------------------------------------------------------------------------------------
    def _fly_to(self, target: np.ndarray, x: np.ndarray, speed_xy: float | None, *, keep_yaw: bool = False,
                speed_up: float | None = None, yaw: float | None = None) -> None:
        p = self.params
        self.ref.track(target, self._dt, p, speed_xy or p.xy_cruise_m_s, speed_up or p.z_v_auto_up_m_s)
        yaw = yaw if yaw is not None else (self._item_yaw if self._kind == "mission" else None)
        if yaw is not None:
            self.yaw = yaw
        elif not keep_yaw and math.hypot(target[0] - x[0], target[1] - x[1]) > YAW_TOWARDS_MIN_DIST_M:
            self.yaw = math.atan2(target[1] - x[1], target[0] - x[0])      # MPC_YAW_MODE 0: towards the target

    def _hold(self, x: np.ndarray) -> None:
        """Loiter at the last position item reached (PX4 after a mission's end), else where the reference is."""
        if not np.isfinite(self.ref.p).all():
            self.ref.reset(x)
            self.ref.v[:] = 0.0
        target = self._last_target if self._last_target is not None else self.ref.p.copy()
        self._fly_to(target, x, None, keep_yaw=True)

    def _descend(self, xy: np.ndarray, x: np.ndarray, landed: bool) -> bool:
        """The Land mode's descent over xy (z on velocity alone); False once the land detector says landed."""
        if landed:
            self.ref.reset(x)
            self.ref.v[:] = 0.0
            return False
        self.ref.p[0:2], self.ref.v[0:2], self.ref.a[:] = xy, 0.0, 0.0
        self.ref.p[2], self.ref.v[2] = math.nan, -self.land_speed(float(x[2]))
        return True

    _dt = 0.004


def _yaw_of(x: np.ndarray) -> float:
    """ENU yaw [rad] of the state's quaternion (w, x, y, z; ENU <- FLU)."""
    w, qx, qy, qz = (float(v) for v in x[6:10])
    return math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
