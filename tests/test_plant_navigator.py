"""The plant's ground-station modes flown in-process on the vehicle core (issue 27 item 2): Mission, Return, the
go-to, and the commander's arming and mode rules around them. The core is driven directly (no socket): the real
physics, the real on-board PX4 cascade, the real land detector; every check is on where the vehicle really went."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from mavlink_bridge.px4 import Px4Mode
from sitl_plant import commander as cmd
from sitl_plant.config import config_from_dict
from sitl_plant.core import MAV_RESULT_CANCELLED, VehicleCore
from sitl_plant.missions import Item
from sitl_plant.navigator import (STATE_ACTIVE, STATE_COMPLETE, STATE_NOT_STARTED, Home, local_from_global)
from sitl_plant.telemetry import global_position

CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MISSION, RTL, HOLD, LAND, TAKEOFF = (cmd.SetMode(CUSTOM, 4, s) for s in (4, 5, 3, 6, 2))
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
OK = M.MAV_RESULT_ACCEPTED


class Flight:
    """A core, its texts and the navigator's events, each with the simulated time and the true position."""

    def __init__(self, **config) -> None:
        self.texts: list[str] = []
        self.core = VehicleCore(config_from_dict({"mavlink": {"gcs": False}, **config}), self._report)
        self.events: list[tuple[float, tuple, np.ndarray]] = []
        home = self.core.config.home
        self.home = Home(home.lat_deg, home.lon_deg, home.alt_amsl_m)

    def _report(self, reply: cmd.Reply) -> None:
        self.texts += [t.text for t in reply.texts]

    @property
    def p(self) -> np.ndarray:
        """True position, world ENU [m]."""
        return self.core.plant.x[0, 0:3].copy()

    def latlon_e7(self, east: float, north: float) -> tuple[int, int]:
        snap = type("Snap", (), {"home": self.core.config.home, "p_ned": np.array([north, east, 0.0])})()
        lat, lon, _ = global_position(snap)
        return round(lat * 1e7), round(lon * 1e7)

    def item(self, command: int, east: float = 0.0, north: float = 0.0, alt: float = 5.0,
             params=(0.0, 1.0, 0.0, math.nan), frame: int = REL) -> Item:
        return Item(frame, command, 0, 1, tuple(params), *self.latlon_e7(east, north), alt)

    def do(self, event) -> cmd.Reply:
        reply = self.core.handle(event)
        self._report(reply)
        return reply

    def run(self, until, limit_s: float, what: str) -> None:
        """Advance until `until()` (checked every control tick) or fail after `limit_s` simulated seconds."""
        core, t_end = self.core, self.core.t + limit_s
        while not until():
            core.advance(core.steps_per_tick)
            for event in core.navigator_events():
                self.events.append((core.t, event, self.p))
                if event[0] == "text":
                    self.texts.append(event[2])
            assert core.t < t_end, f"{what}: not within {limit_s:g} s; at {self.p.round(2)}, {core.commander.mode}"

    def reached(self) -> list[int]:
        return [e[1] for _, e, _ in self.events if e[0] == "reached"]


def square_mission(f: Flight) -> list[Item]:
    return [f.item(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 5.0, (0, 0, 0, math.nan)),
            f.item(M.MAV_CMD_NAV_WAYPOINT, 12, 0, 5.0),
            f.item(M.MAV_CMD_NAV_WAYPOINT, 12, 12, 6.0),
            f.item(M.MAV_CMD_NAV_LOITER_TIME, 0, 12, 5.0, (2.0, 0, 0, math.nan)),
            f.item(M.MAV_CMD_NAV_LAND, 0, 12, 0.0, (0, 0, 0, math.nan))]


def test_projection_round_trip():
    home = Home(47.397742, 8.545594, 488.0)
    snap = type("Snap", (), {"home": home, "p_ned": np.array([-30.0, 120.0, 0.0])})()
    lat, lon, _ = global_position(snap)
    east, north = local_from_global(home, lat, lon)
    assert (east, north) == pytest.approx((120.0, -30.0), abs=1e-6)


def test_mission_flies_every_item_in_order_and_lands_on_the_land_item():
    f = Flight()
    f.core.set_mission(square_mission(f))
    assert f.core.navigator.state == STATE_NOT_STARTED and f.core.commander.mission_valid
    assert f.do(cmd.Arm()).result == OK and f.do(MISSION).result == OK
    f.run(lambda: not f.core.commander.armed, 90.0, "mission to its landing and disarm")
    assert f.reached() == [0, 1, 2, 3, 4]
    where = {e[1]: p for _, e, p in f.events if e[0] == "reached"}
    assert where[0][2] == pytest.approx(5.0, abs=0.8)                          # NAV_MC_ALT_RAD
    assert np.hypot(*(where[1][:2] - (12, 0))) <= 1.0 + 0.5                    # its radius, then 0.5 s hold drift
    assert where[2][2] == pytest.approx(6.0, abs=0.8)
    t_loiter = [t for t, e, _ in f.events if e == ("reached", 2) or e == ("reached", 3)]
    assert t_loiter[1] - t_loiter[0] >= 2.0                                    # loiter 2 s (plus the way there)
    assert np.hypot(*(f.p[:2] - (0, 12))) < 0.5 and f.p[2] == 0.0              # down on the land item's spot
    states = [e[3] for _, e, _ in f.events if e[0] == "current"]
    assert states[:2] == [STATE_NOT_STARTED, STATE_ACTIVE] and states[-2:] == [STATE_COMPLETE, STATE_NOT_STARTED]
    assert "Disarmed by landing" in f.texts
    # PX4: a completed mission starts over once down and disarmed; the mode stays Mission (the user's choice)
    assert (f.core.navigator.current, f.core.navigator.state) == (0, STATE_NOT_STARTED)
    assert f.core.commander.mode is Px4Mode.AUTO_MISSION


def test_mission_without_takeoff_item_climbs_first_then_holds_at_the_end():
    f = Flight()
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 8, 0, 4.0), f.item(M.MAV_CMD_NAV_WAYPOINT, 8, 8, 4.0)])
    f.do(cmd.Arm())
    f.do(MISSION)
    f.run(lambda: f.core.commander.landed is False and f.p[2] > 3.0, 10.0, "climb")
    assert np.hypot(*f.p[:2]) < 0.3                   # straight up where it stood (PX4 inserts a takeoff)
    f.run(lambda: f.core.navigator.state == STATE_COMPLETE, 40.0, "mission end")
    f.run(lambda: f.core.t > 40.0, 60.0, "hold")
    end = f.p
    assert end == pytest.approx((8.0, 8.0, 4.0), abs=0.2)               # PX4 loiters at the last waypoint
    f.run(lambda: f.core.t > 45.0, 60.0, "hold")
    assert np.linalg.norm(f.p - end) < 0.1 and f.core.commander.armed


def test_pause_in_hold_resumes_at_the_current_item():
    f = Flight()
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 0, 0, 4.0), f.item(M.MAV_CMD_NAV_WAYPOINT, 20, 0, 4.0),
                        f.item(M.MAV_CMD_NAV_WAYPOINT, 20, 10, 4.0)])
    f.do(cmd.Arm())
    f.do(MISSION)
    f.run(lambda: f.core.navigator.current == 1 and f.p[0] > 5.0, 30.0, "on the way to item 1")
    assert f.do(HOLD).result == OK
    f.run(lambda: np.linalg.norm(f.core.plant.x[0, 3:6]) < 0.2 and f.core.t > 20, 30.0, "stopped in Hold")
    paused = f.p
    f.run(lambda: f.core.t > 25, 10.0, "holding")
    assert np.linalg.norm(f.p - paused) < 0.3 and f.core.navigator.current == 1
    f.do(MISSION)
    f.run(lambda: f.core.navigator.state == STATE_COMPLETE, 40.0, "resumed mission")
    assert f.reached() == [0, 1, 2]


def test_return_climbs_returns_descends_lands_and_disarms_at_home():
    f = Flight(params={"RTL_RETURN_ALT": 8.0, "RTL_DESCEND_ALT": 5.0, "RTL_LAND_DELAY": 1.0})
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 15, -10, 3.0)])
    f.do(cmd.Arm())
    f.do(MISSION)
    f.run(lambda: f.core.navigator.state == STATE_COMPLETE, 40.0, "out")
    assert f.do(RTL).result == OK
    top = [0.0]
    f.run(lambda: top.__setitem__(0, max(top[0], f.p[2])) or not f.core.commander.armed, 90.0, "return")
    assert top[0] == pytest.approx(8.0, abs=0.8)                      # climbed to RTL_RETURN_ALT
    assert np.hypot(*f.p[:2]) < 2.0 and f.p[2] == 0.0                 # landed within 2 m of home
    assert any(t.startswith("RTL: start return") for t in f.texts) and "Disarmed by landing" in f.texts
    assert f.core.commander.mode is Px4Mode.AUTO_MISSION              # Return prevents arming: not kept


def test_return_on_the_ground_does_nothing():
    f = Flight()
    f.do(cmd.Arm())
    assert f.do(RTL).result == OK
    f.run(lambda: f.core.t > 1.0, 2.0, "idle")
    assert f.p[2] == 0.0 and "RTL: Already landed, not executing RTL" in f.texts


def test_mission_return_item_hands_over_to_return():
    f = Flight(params={"RTL_RETURN_ALT": 4.0, "RTL_DESCEND_ALT": 4.0})
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 6, 6, 4.0),
                        Item(M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1, (0, 0, 0, 0), 0, 0, 0.0)])
    f.do(cmd.Arm())
    f.do(MISSION)
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_RTL, 30.0, "handed over")
    f.run(lambda: not f.core.commander.armed, 60.0, "landed at home")
    assert np.hypot(*f.p[:2]) < 2.0 and f.reached() == [0, 1]


def test_goto_flies_there_and_holds():
    f = Flight()
    f.do(cmd.Arm())
    f.do(TAKEOFF)
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_LOITER, 15.0, "takeoff")
    lat, lon = f.latlon_e7(10.0, -6.0)
    reply = f.core.navigator_command(M.MAV_CMD_DO_REPOSITION, (-1.0, 1.0, 0.0, math.nan, lat * 1e-7, lon * 1e-7,
                                                               f.home.alt_amsl_m + 4.0))
    assert reply.result == OK and f.core.commander.mode is Px4Mode.AUTO_LOITER
    f.run(lambda: f.core.t > 20.0, 25.0, "go-to")
    assert f.p == pytest.approx((10.0, -6.0, 4.0), abs=0.2)
    f.run(lambda: f.core.t > 25.0, 6.0, "holding")
    assert f.p == pytest.approx((10.0, -6.0, 4.0), abs=0.2)
    assert f.do(LAND).result == OK                                     # Land still lands where it is
    f.run(lambda: not f.core.commander.armed, 30.0, "land")
    assert f.p[:2] == pytest.approx((10.0, -6.0), abs=0.3)


def test_goto_on_the_ground_switches_to_hold_but_stays():
    f = Flight()
    f.do(cmd.Arm())
    reply = f.core.navigator_command(M.MAV_CMD_DO_REPOSITION, (-1.0, 1.0, 0.0, math.nan, 47.3978, 8.5457, 500.0))
    assert reply.result == OK
    f.run(lambda: f.core.t > 1.0, 2.0, "idle")
    assert f.p[2] == 0.0


def test_mission_start_command_arms_and_starts_at_param1():
    f = Flight()
    items = [f.item(M.MAV_CMD_NAV_WAYPOINT, 0, 0, 3.0), f.item(M.MAV_CMD_NAV_WAYPOINT, 5, 0, 3.0)]
    assert f.core.navigator_command(M.MAV_CMD_MISSION_START, (0, 0, 0, 0, 0, 0, 0)).result == M.MAV_RESULT_DENIED
    assert "Mission start denied! No valid mission" in [t.text for t in
                                                        f.core.navigator_command(M.MAV_CMD_MISSION_START,
                                                                                 (0,) * 7).texts]
    f.core.set_mission(items)
    assert f.core.navigator_command(M.MAV_CMD_MISSION_START, (1, 0, 0, 0, 0, 0, 0)).result == OK
    assert f.core.commander.armed and f.core.commander.mode is Px4Mode.AUTO_MISSION
    f.run(lambda: f.core.navigator.state == STATE_COMPLETE, 30.0, "mission from item 1")
    assert f.reached() == [1]


def test_land_start_continues_at_the_marker_or_is_cancelled_without_one():
    f = Flight()
    f.do(cmd.Arm())
    assert f.core.navigator_command(M.MAV_CMD_DO_LAND_START, (0,) * 7).result == MAV_RESULT_CANCELLED
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 0, 30, 3.0),
                        Item(M.MAV_FRAME_MISSION, M.MAV_CMD_DO_LAND_START, 0, 1, (0, 0, 0, 0), 0, 0, 0.0),
                        f.item(M.MAV_CMD_NAV_WAYPOINT, 4, 0, 3.0), f.item(M.MAV_CMD_NAV_LAND, 4, 0, 0.0)])
    f.do(TAKEOFF)
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_LOITER, 15.0, "takeoff")
    assert f.core.navigator_command(M.MAV_CMD_DO_LAND_START, (0,) * 7).result == OK
    f.run(lambda: not f.core.commander.armed, 40.0, "the mission's landing")
    assert f.reached() == [1, 2, 3] and f.p[:2] == pytest.approx((4.0, 0.0), abs=0.3)


def test_change_speed_item_sets_the_cruise_speed():
    f = Flight()
    f.core.set_mission([f.item(M.MAV_CMD_NAV_WAYPOINT, 0, 0, 3.0),
                        Item(M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, (1, 2.0, -1, 0), 0, 0, math.nan),
                        f.item(M.MAV_CMD_NAV_WAYPOINT, 30, 0, 3.0)])
    f.do(cmd.Arm())
    f.do(MISSION)
    f.run(lambda: f.core.navigator.state == STATE_COMPLETE, 60.0, "slow mission")
    t = {e[1]: t for t, e, _ in f.events if e[0] == "reached"}
    assert 30.0 / 2.2 < t[2] - t[1] < 30.0 / 1.7                        # 2 m/s, not MPC_XY_CRUISE 5 m/s


@pytest.mark.parametrize("mode, allowed, text", [
    (TAKEOFF, True, None), (HOLD, True, None), (LAND, False, "Mode not suitable for arming"),
    (RTL, False, "Mode not suitable for arming"), (MISSION, False, "No valid mission")])
def test_arming_in_each_mode_as_px4(mode, allowed, text):
    f = Flight()
    assert f.do(mode).result == OK                        # any mode is accepted while disarmed (PX4)
    reply = f.do(cmd.Arm())
    assert (reply.result == OK) is allowed
    if text:
        assert text in reply.texts[0].text


def test_arming_in_takeoff_mode_takes_off():
    f = Flight()
    f.do(TAKEOFF)
    assert f.do(cmd.Arm()).result == OK
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_LOITER, 15.0, "takeoff")
    assert f.p[2] == pytest.approx(2.5, abs=0.15)


def test_after_a_landing_in_land_the_mode_is_the_last_one_that_arms():
    f = Flight()
    f.do(TAKEOFF)
    f.do(cmd.Arm())
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_LOITER, 15.0, "takeoff")
    f.do(LAND)
    f.run(lambda: not f.core.commander.armed, 30.0, "land")
    assert f.core.commander.mode is Px4Mode.AUTO_LOITER                 # Hold: the last mode set that arms
    assert f.do(cmd.Arm()).result == OK                                 # armed again at once


def test_switching_to_mission_in_the_air_needs_a_valid_mission():
    f = Flight()
    f.do(TAKEOFF)
    f.do(cmd.Arm())
    f.run(lambda: f.core.commander.mode is Px4Mode.AUTO_LOITER, 15.0, "takeoff")
    reply = f.do(MISSION)
    assert reply.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert reply.texts[0].text == "Switching to Mission is currently not available"
