"""A ground station on MAVSDK 4.1 (PyPI `mavsdk`, the native binding over libcmavsdk), run as its own process by
tests/test_plant_mavsdk.py against a real `sitl-plant`: what a new user's script does, step by step, printing one
JSON line per step ({"step": ..., ...}) and a last line {"step": "done"}; an exception prints
{"step": "error", "error": ...} and exits 1.

    python tests/mavsdk_client.py UDP_PORT
"""
from __future__ import annotations

import json
import math
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry

EARTH_RADIUS_M = 6371000.0
# The mission: three waypoints 15 m apart around home at 5-6 m (relative), 1 m acceptance radius, 5 m/s.
WAYPOINTS_NE_ALT = ((0.0, 15.0, 5.0), (15.0, 15.0, 6.0), (15.0, 0.0, 5.0))
GOTO_NE_ALT = (5.0, 5.0, 4.0)


def say(step: str, **fields) -> None:
    print(json.dumps({"step": step, **fields}), flush=True)


def offset(lat0: float, lon0: float, north: float, east: float) -> tuple[float, float]:
    """The latitude/longitude [deg] of a point north/east [m] of (lat0, lon0) (small distances)."""
    return (lat0 + math.degrees(north / EARTH_RADIUS_M),
            lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0)))))


def distance_ne(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    return (math.radians(lat - lat0) * EARTH_RADIUS_M,
            math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0)))


def wait(predicate, timeout_s: float, what: str) -> float:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{what}: not within {timeout_s:g} s")
        time.sleep(0.05)
    return time.monotonic() - t0


def main(port: int) -> None:
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = sdk.first_autopilot(30.0)
    if system is None:
        raise TimeoutError("no autopilot within 30 s")
    tel, act, mis, par = Telemetry(system), Action(system), Mission(system), Param(system)
    # parameters: a good one set, an out-of-range one refused at once with the reason
    par.set_param_float("RTL_RETURN_ALT", 7.0)
    par.set_param_float("RTL_DESCEND_ALT", 4.0)
    t0 = time.monotonic()
    try:
        par.set_param_float("MPC_XY_CRUISE", 100.0)
        refused = "accepted"
    except Exception as exc:                     # mavsdk.plugins.param.ParamError
        result = getattr(exc, "result", None)
        refused = getattr(result, "name", str(exc))
    say("param", out_of_range=refused, answer_s=time.monotonic() - t0,
        cruise=par.get_param_float("MPC_XY_CRUISE"), rtl_alt=par.get_param_float("RTL_RETURN_ALT"))
    wait(lambda: tel.home().latitude_deg not in (0.0,) and math.isfinite(tel.home().latitude_deg), 20.0, "home")
    home = tel.home()
    items = []
    for north, east, alt in WAYPOINTS_NE_ALT:
        lat, lon = offset(home.latitude_deg, home.longitude_deg, north, east)
        items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt, speed_m_s=5.0,
                                 is_fly_through=False, acceptance_radius_m=1.0))
    mis.set_return_to_launch_after_mission(False)
    mis.upload_mission(MissionPlan(items))
    down = mis.download_mission().mission_items
    say("download", items=[[d.latitude_deg, d.longitude_deg, d.relative_altitude_m] for d in down],
        uploaded=[[i.latitude_deg, i.longitude_deg, i.relative_altitude_m] for i in items])
    act.arm()
    mis.start_mission()
    seconds = wait(mis.is_mission_finished, 120.0, "mission")
    p = tel.position()
    progress = mis.mission_progress()
    last = WAYPOINTS_NE_ALT[-1]
    n, e = distance_ne(home.latitude_deg, home.longitude_deg, p.latitude_deg, p.longitude_deg)
    say("mission", seconds=seconds, current=progress.current, total=progress.total,
        error_m=math.dist((n, e, p.relative_altitude_m), last), armed=tel.armed(), in_air=tel.in_air())
    lat, lon = offset(home.latitude_deg, home.longitude_deg, GOTO_NE_ALT[0], GOTO_NE_ALT[1])
    act.goto_location(lat, lon, home.absolute_altitude_m + GOTO_NE_ALT[2], float("nan"))

    def at_goto():
        q = tel.position()
        n, e = distance_ne(home.latitude_deg, home.longitude_deg, q.latitude_deg, q.longitude_deg)
        return math.dist((n, e, q.relative_altitude_m), GOTO_NE_ALT) < 0.3
    seconds = wait(at_goto, 60.0, "go-to")
    time.sleep(3.0)
    q = tel.position()
    n, e = distance_ne(home.latitude_deg, home.longitude_deg, q.latitude_deg, q.longitude_deg)
    say("goto", seconds=seconds, error_after_3s_m=math.dist((n, e, q.relative_altitude_m), GOTO_NE_ALT),
        flight_mode=str(tel.flight_mode()))
    top = [0.0]

    def disarmed():
        top[0] = max(top[0], tel.position().relative_altitude_m)
        return not tel.armed()
    act.return_to_launch()
    seconds = wait(disarmed, 120.0, "return, landing and disarm")
    q = tel.position()
    n, e = distance_ne(home.latitude_deg, home.longitude_deg, q.latitude_deg, q.longitude_deg)
    say("return", seconds=seconds, home_distance_m=math.hypot(n, e), height_m=q.relative_altitude_m,
        highest_m=top[0], armed=tel.armed(), in_air=tel.in_air())
    say("done")


if __name__ == "__main__":
    try:
        main(int(sys.argv[1]))
    except Exception as exc:                     # the test reads this line
        say("error", error=f"{type(exc).__name__}: {exc}")
        sys.exit(1)
