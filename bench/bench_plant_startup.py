"""Start-up of `sitl-plant`: process start -> first HEARTBEAT, and the first answers after it.

    .venv/bin/python bench/bench_plant_startup.py [--runs 5] [--lockstep] [--cold]

Per run (a fresh process on free ports, a raw UDP client bound where the plant sends): the time from spawning the
process to its first HEARTBEAT; then a COMMAND_LONG (REQUEST_MESSAGE AUTOPILOT_VERSION) right after it and the time
to its COMMAND_ACK; with --lockstep also one body-rate setpoint and the time to the ODOMETRY it advances (the first
control tick). Medians over the runs. With a warm numba cache (the default, the repository's __pycache__) this is
what a user sees on every start; --cold points NUMBA_CACHE_DIR at an empty temporary directory per run, i.e. a
fresh checkout (every kernel compiled).
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def free_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def wait_type(sock, parser, name: str, timeout_s: float):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        sock.settimeout(max(1e-3, end - time.monotonic()))
        try:
            data, addr = sock.recvfrom(65536)
        except socket.timeout:
            break
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == name:
                return m, addr
    return None, None


def one_run(lockstep: bool, cold: bool) -> dict[str, float]:
    port, remote = free_ports(2)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    parser = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    parser.robust_parsing = True
    env = dict(os.environ)
    tmp = tempfile.TemporaryDirectory() if cold else None
    if tmp is not None:
        env["NUMBA_CACHE_DIR"] = tmp.name
    cmd = [sys.executable, "-m", "sitl_plant", "--port", str(port), "--remote-port", str(remote), "--no-gcs"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd + (["--lockstep"] if lockstep else []), cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        hb, addr = wait_type(sock, parser, "HEARTBEAT", 300.0)
        out = {"heartbeat_s": time.monotonic() - t0}
        t1 = time.monotonic()
        sock.sendto(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                         mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0,
                                                         0).pack(parser), addr)
        wait_type(sock, parser, "COMMAND_ACK", 300.0)
        out["first_ack_s"] = time.monotonic() - t1
        if lockstep:
            t2 = time.monotonic()
            sock.sendto(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0,
                                                                    0.0).pack(parser), addr)
            wait_type(sock, parser, "ODOMETRY", 300.0)
            out["first_tick_s"] = time.monotonic() - t2
        return out
    finally:
        proc.terminate()
        proc.wait(10)
        sock.close()
        if tmp is not None:
            tmp.cleanup()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--cold", action="store_true")
    args = ap.parse_args()
    runs = [one_run(args.lockstep, args.cold) for _ in range(args.runs)]
    mode = ("lockstep" if args.lockstep else "real time") + (", cold cache" if args.cold else ", warm cache")
    print(f"sitl-plant start-up ({mode}), {args.runs} runs, medians [s]:")
    for key in runs[0]:
        values = [r[key] for r in runs]
        print(f"  {key:14s} {statistics.median(values):7.3f}   (min {min(values):.3f}, max {max(values):.3f})")


if __name__ == "__main__":
    main()
