"""MAVProxy (from PyPI, headless: its commands on stdin, its console on stdout) against a real `sitl-plant`
process on the ground-station link, the flow a PX4 SITL user runs (issue 18 item 2): connect, parameters with
no FTP wait, `wp list` answers 0, arm, `takeoff 3` (AMSL, below home: PX4 takes MIS_TAKEOFF_ALT and says so),
Land, auto-disarm. Real time: in lockstep the plant's time stands still without an offboard client."""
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
                                 "--default-modules=cmdlong,param,wp,mode,arm,misc", f"--state-basedir={tmp_path}",
                                 "--nowait"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
        try:
            con = Console(proc)
            con.expect(r"Detected vehicle 1:1", 20.0)
            t0 = time.monotonic()
            con.expect(r"Received 53 parameters", 20.0)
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
            con.send("long NAV_LAND 0 0 0 0 0 0 0")
            con.expect(r"Landing at current position", 10.0)
            con.expect(r"DISARMED", 40.0)                           # landed, then COM_DISARM_LAND
        finally:
            proc.kill()                  # MAVProxy ignores SIGTERM while its module threads run
            proc.wait(timeout=10)
