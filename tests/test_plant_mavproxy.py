"""MAVProxy (from PyPI, headless: its commands on stdin, its console on stdout) against a real `sitl-plant`
process on the ground-station link, the flow a PX4 SITL user runs (issue 18 item 2): connect, parameters with
no FTP wait, `wp list` answers 0, arm, `takeoff 3` (AMSL, below home: PX4 takes MIS_TAKEOFF_ALT and says so),
Land, auto-disarm; on the way it shows the HUD, GPS and battery streams and never a false "fence breach" (its
fence module reads SYS_STATUS's GEOFENCE health bit). Real time: in lockstep the plant's time stands still
without an offboard client."""
from __future__ import annotations

import math
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl_plant.params_protocol import PARAM_SPECS
from tests.plant_harness import PlantProcess

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')")


class Console:
    """MAVProxy's stdout lines on a queue (a reader thread), `expect(regex)` waits for the next matching one."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.lines, self.seen = proc, queue.Queue(), []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout: float) -> re.Match:
        t_end = time.monotonic() + timeout
        while (left := t_end - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(line)
            if (m := re.search(pattern, line)) is not None:
                return m
        raise AssertionError(f"MAVProxy never printed /{pattern}/ in {timeout:g} s; last lines:\n"
                             + "".join(self.seen[-15:]))


def test_mavproxy_connect_params_wp_list_takeoff_land(tmp_path):
    with PlantProcess(tmp_path, gcs=True) as plant:
        proc = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{plant.gcs_remote_port}", "--source-system=255",
                                 "--default-modules=cmdlong,param,wp,mode,arm,misc,fence", f"--state-basedir={tmp_path}",
                                 "--nowait"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
        try:
            con = Console(proc)
            con.expect(r"Detected vehicle 1:1", 20.0)
            t0 = time.monotonic()
            con.expect(rf"Received {len(PARAM_SPECS)} parameters", 20.0)
            assert time.monotonic() - t0 < 5.0, "parameter download waited (MAVProxy's FTP timeout is 6 s)"
            con.send("wp list")
            con.expect(r"Requesting 0 waypoints", 10.0)
            con.send("arm throttle")
            con.expect(r"Armed by external command", 10.0)
            con.send("takeoff 3")
            con.expect(r"NAV_TAKEOFF: ACCEPTED", 10.0)
            con.expect(r"Using minimum takeoff altitude: 2\.50 m", 5.0)
            con.expect(r"Mode LOITER", 20.0)                        # take-off done: Hold (PX4's loiter)
            height_m, t_end = math.nan, time.monotonic() + 10.0
            while not abs(height_m - 2.5) < 0.05 and time.monotonic() < t_end:   # Hold settles on the waypoint
                con.send("status LOCAL_POSITION_NED")
                height_m = -float(con.expect(r"LOCAL_POSITION_NED .*?z : (-?[\d.]+)", 10.0).group(1))
            assert abs(height_m - 2.5) < 0.05, f"holds at {height_m:.2f} m, not MIS_TAKEOFF_ALT 2.5 m"
            _check_ground_station_streams(con)
            con.send("long NAV_LAND 0 0 0 0 0 0 0")
            con.expect(r"Landing at current position", 10.0)
            con.expect(r"DISARMED", 40.0)                           # landed, then COM_DISARM_LAND
        finally:
            proc.kill()                  # MAVProxy ignores SIGTERM while its module threads run
            proc.wait(timeout=10)
    # SYS_STATUS came at 1 Hz all along: the fence module would have said "fence breach" at the first one
    seen = "".join(con.seen) + "".join(iter_queue(con.lines))
    assert "SYS_STATUS" in seen and "fence breach" not in seen and "fence present" not in seen


# A QGC WPL 110 file as `wp load` reads it: take-off to 4 m, a waypoint 15 m north, the DO_LAND_START marker, a
# waypoint 15 m north and 15 m east, land there (frame 3: global, altitude relative to home; frame 2: no position).
MISSION_WPL = """QGC WPL 110
0\t1\t3\t22\t0\t0\t0\t0\t47.397742\t8.545594\t4.0\t1
1\t0\t3\t16\t0\t1.0\t0\t0\t47.397877\t8.545594\t4.0\t1
2\t0\t2\t189\t0\t0\t0\t0\t0\t0\t0\t1
3\t0\t3\t16\t0\t1.0\t0\t0\t47.397877\t8.545794\t4.0\t1
4\t0\t3\t21\t0\t0\t0\t0\t47.397877\t8.545794\t0.0\t1
"""


def start_mavproxy(tmp_path: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--source-system=255",
                             "--default-modules=cmdlong,param,wp,mode,arm,misc", f"--state-basedir={tmp_path}",
                             "--nowait"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=tmp_path)


def test_mavproxy_mission_upload_land_command_and_mode_workaround(tmp_path):
    """`wp load` and `wp list` round trip; `land` (MAVProxy sends MAV_CMD_DO_LAND_START, not NAV_LAND) is
    CANCELLED without a landing in the mission, as newer PX4 answers, and with the mission's DO_LAND_START marker
    continues the mission there to its land item, lands and disarms on that spot; the README's `mode` workaround
    (DO_SET_MODE with PX4's main and sub mode) switches to Mission and back to Hold."""
    (tmp_path / "mission.txt").write_text(MISSION_WPL)
    with PlantProcess(tmp_path, gcs=True) as plant:
        proc = start_mavproxy(tmp_path, plant.gcs_remote_port)
        try:
            con = Console(proc)
            con.expect(r"Detected vehicle 1:1", 20.0)
            con.expect(rf"Received {len(PARAM_SPECS)} parameters", 20.0)
            con.send("arm throttle")
            con.expect(r"Armed by external command", 10.0)
            con.send("takeoff 3")
            con.expect(r"Mode LOITER", 20.0)
            con.send("land")                                           # no mission yet
            con.expect(r"AP: planned mission landing not available", 10.0)   # with COMMAND_ACK CANCELLED (6)
            con.send("wp load mission.txt")
            con.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 15.0)
            con.send("wp list")
            con.expect(r"Requesting 5 waypoints", 10.0)
            listed = [con.expect(rf"^{cmd} 3? ?.*", 10.0).group(0) for cmd in (22, 16, 189, 16, 21)]
            assert "47.3978770000 8.5457940000" in listed[4]
            con.send("long DO_SET_MODE 1 4 4")                         # the workaround: Mission
            con.expect(r"Mode MISSION", 10.0)
            con.send("long DO_SET_MODE 1 4 3")                         # Hold
            con.expect(r"Mode LOITER", 10.0)
            con.send("land")
            con.expect(r"DO_LAND_START: ACCEPTED", 10.0)
            con.expect(r"waypoint 2", 10.0)                            # the marker (MISSION_CURRENT)
            con.expect(r"waypoint 4", 30.0)                            # via item 3 to the land item
            con.expect(r"Landing detected", 40.0)
            con.expect(r"DISARMED", 20.0)
        finally:
            proc.kill()
            proc.wait(timeout=10)
    rc, stats, _ = plant.result
    x_east, y_north, z = stats["final_state"]["p_enu_m"]
    # the land item's spot: 15 m north (0.000135 deg) and 15 m east (0.0002 deg of longitude at 47.4 deg)
    assert rc == 0 and not stats["final_state"]["armed"] and z == 0.0
    assert math.hypot(x_east - 15.04, y_north - 15.01) < 0.5


def iter_queue(q: queue.Queue):
    while True:
        try:
            yield q.get_nowait()
        except queue.Empty:
            return


def _check_ground_station_streams(con: Console) -> None:
    """What a HUD, a GPS panel and a battery panel read, hovering at 2.5 m above home (488 m AMSL)."""
    con.send("status VFR_HUD")
    hud = con.expect(r"VFR_HUD .*?alt : ([\d.]+).*?climb : (-?[\d.e-]+)", 10.0)
    assert abs(float(hud.group(1)) - 490.5) < 0.1 and abs(float(hud.group(2))) < 0.2
    con.send("status GPS_RAW_INT")
    gps = con.expect(r"GPS_RAW_INT .*?fix_type : (\d+).*?satellites_visible : (\d+)", 10.0)
    assert (gps.group(1), gps.group(2)) == ("3", "10")
    con.send("status BATTERY_STATUS")
    bat = con.expect(r"BATTERY_STATUS .*?voltages : \[(\d+),.*?current_battery : (\d+).*?battery_remaining : (\d+)",
                     10.0)
    volts, amps, pct = int(bat.group(1)) / 1000, int(bat.group(2)) / 100, int(bat.group(3))
    assert 11.0 < volts < 12.2 and 2.0 < amps < 8.0 and 95 <= pct <= 100     # a 3S pack, hovering
    con.send("status SYS_STATUS")
    con.expect(r"SYS_STATUS .*?voltage_battery : (\d+)", 10.0)
