"""Lockstep real-time factor: a 30 s hover at 250 Hz over real UDP, `sitl-plant --lockstep` and a minimal pymavlink
client (one body-rate + thrust setpoint per ODOMETRY, thrust = hover + PD on altitude), separate processes.

    .venv/bin/python bench/bench_lockstep.py [--runs 3] [--seconds 30] [--pin CPU] [--no-pin]

Prints the real-time factor of each run and the median, and the CPU time per step of each process (from
/proc/PID/stat and time.process_time), whose sum bounds the factor on one otherwise idle CPU: on a shared machine
the wall-clock factor depends on the neighbours, the CPU figures much less. By default both processes are pinned to one CPU
(performance-notes.md: a tight request-response pair is faster on one vCPU of this VM); --no-pin lets the OS place
them. The client is deliberately plain pymavlink (parse_buffer on raw datagrams), i.e. what a stock client costs.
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

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from mavlink_bridge.transport import free_udp_ports  # noqa: E402
from sitl_plant.vehicle.params import load_vehicle  # noqa: E402
from sitl_plant.vehicle.px4_control import hover_thrust_normalised  # noqa: E402

PERIOD_S = 0.004
Z_REF_M = 1.0                   # hover height (NED z = -1)
KP, KD = 0.15, 0.12             # altitude PD on normalised thrust


class Client:
    """A bound UDP socket on the plant's remote port and a pymavlink codec (sysid 245 / compid 190)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        self.mav.robust_parsing = True
        self.plant_addr = None

    def recv(self, timeout: float = 5.0) -> list:
        self.sock.settimeout(timeout)
        data, self.plant_addr = self.sock.recvfrom(65535)
        return self.mav.parse_buffer(data) or []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.plant_addr)

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        while True:
            for m in self.recv():
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result

    def setpoint(self, thrust: float, time_boot_ms: int) -> None:
        self.send(mavlink.MAVLink_set_attitude_target_message(time_boot_ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0],
                                                              0.0, 0.0, 0.0, thrust))

    def next_odometry(self, after_us: int):
        while True:
            for m in self.recv():
                if m.get_type() == "ODOMETRY" and m.time_usec > after_us:
                    return m


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process [s] (/proc/PID/stat fields 14 and 15, in clock ticks)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_run(seconds: float, pin: int | None) -> tuple[float, float, float, float]:
    """(real-time factor, CPU us per step of the plant, of the client, final altitude error [m]) of one flight."""
    plant_port, client_port = free_udp_ports(2)
    cmd = [sys.executable, "-m", "sitl_plant", "--lockstep", "--no-gcs", "--port", str(plant_port),
           "--remote-port", str(client_port)]
    if pin is not None:
        cmd += ["--cpu", str(pin)]
        os.sched_setaffinity(0, {pin})
    client = Client(client_port)
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        proc.stderr.readline()                         # banner: sockets bound
        hover = hover_thrust_normalised(load_vehicle("os4"))
        while client.plant_addr is None:
            client.recv()
        client.setpoint(0.0, 0)
        odo = client.next_odometry(0)
        assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        n = round(seconds / PERIOD_S)
        t0, plant_cpu0, client_cpu0 = time.perf_counter(), cpu_seconds(proc.pid), time.process_time()
        for _ in range(n):
            thrust = hover + KP * (Z_REF_M + odo.z) + KD * odo.vz       # NED: height = -z
            client.setpoint(min(max(thrust, 0.0), 1.0), odo.time_usec // 1000)
            odo = client.next_odometry(odo.time_usec)
        wall = time.perf_counter() - t0
        plant_us = (cpu_seconds(proc.pid) - plant_cpu0) / n * 1e6
        client_us = (time.process_time() - client_cpu0) / n * 1e6
        return n * PERIOD_S / wall, plant_us, client_us, abs(Z_REF_M + odo.z)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        client.sock.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--pin", type=int, default=0, help="CPU to pin both processes to (default 0)")
    ap.add_argument("--no-pin", action="store_true")
    args = ap.parse_args()
    pin = None if args.no_pin else args.pin
    factors, ceilings = [], []
    for i in range(args.runs):
        rtf, plant_us, client_us, err = one_run(args.seconds, pin)
        factors.append(rtf)
        ceilings.append(PERIOD_S * 1e6 / (plant_us + client_us))
        print(f"run {i + 1}: {rtf:.1f}x real time ({args.seconds:g} s hover at 250 Hz, altitude error {err:.3f} m); "
              f"CPU per step: plant {plant_us:.0f} us, client {client_us:.0f} us")
    where = "both pinned to CPU %d" % pin if pin is not None else "not pinned"
    print(f"lockstep real-time factor, median of {args.runs}: {statistics.median(factors):.1f}x ({where}); "
          f"CPU-bound ceiling (one CPU, nothing else running): {statistics.median(ceilings):.1f}x")


if __name__ == "__main__":
    main()
