"""Real-time mode: period jitter of a 250 Hz telemetry stream as a client receives it.

    .venv/bin/python bench/bench_realtime_jitter.py [--runs 3] [--seconds 20] [--rt-priority P]

Starts `sitl-plant` (real time, loopback), asks for HIGHRES_IMU at 250 Hz (SET_MESSAGE_INTERVAL 4000 us), then
timestamps every HIGHRES_IMU on arrival (time.monotonic in a blocking recv loop) and reports, per run, the p50 / p99
/ max of |arrival period - 4 ms| and the plant's own stamp periods; the medians over runs last.
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.transport import free_udp_ports  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERIOD_US = 4000


def one_run(seconds: float, rt_priority: int | None) -> tuple[float, float, float, int]:
    """(p50, p99, max) of |arrival period - 4 ms| [ms] and the number of stamp periods that were not 4 ms."""
    plant_port, client_port = free_udp_ports(2)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", client_port))
    sock.settimeout(5.0)
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    mav.robust_parsing = True
    extra = [] if rt_priority is None else ["--rt-priority", str(rt_priority)]
    proc = subprocess.Popen([sys.executable, "-m", "sitl_plant", "--no-gcs", "--port", str(plant_port),
                             "--remote-port", str(client_port), *extra], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        proc.stderr.readline()
        _, addr = sock.recvfrom(65535)
        cmd = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                   mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, PERIOD_US, 0, 0, 0, 0, 0)
        sock.sendto(cmd.pack(mav), addr)
        arrivals, stamps = [], []
        t_start = time.monotonic() + 1.0          # let the new rate settle
        t_end = t_start + seconds
        while True:
            data, _ = sock.recvfrom(65535)
            now = time.monotonic()
            if now > t_end:
                break
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HIGHRES_IMU" and now >= t_start:
                    arrivals.append(now)
                    stamps.append(m.time_usec)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        sock.close()
    jitter_ms = np.abs(np.diff(arrivals) * 1e3 - PERIOD_US / 1e3)
    off_grid = int(np.count_nonzero(np.diff(stamps) != PERIOD_US))
    return float(np.percentile(jitter_ms, 50)), float(np.percentile(jitter_ms, 99)), float(jitter_ms.max()), \
        off_grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rt-priority", type=int, help="run the plant and this client under SCHED_FIFO at this priority")
    args = ap.parse_args()
    if args.rt_priority is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
    p99s = []
    for i in range(args.runs):
        p50, p99, worst, off_grid = one_run(args.seconds, args.rt_priority)
        p99s.append(p99)
        print(f"run {i + 1}: |period - 4 ms| p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {worst:.3f} ms; "
              f"plant stamps off the 4 ms grid: {off_grid}")
    how = "normal scheduling" if args.rt_priority is None else f"SCHED_FIFO {args.rt_priority}"
    print(f"250 Hz HIGHRES_IMU period jitter p99, median of {args.runs}: {statistics.median(p99s):.3f} ms ({how})")


if __name__ == "__main__":
    main()
