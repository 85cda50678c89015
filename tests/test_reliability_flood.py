"""Issue 17 case 5, measured: a foreign flood while the default actuator-mode hover flies in real time.

Other local processes (tests/burners.py, each on its own port) send junk datagrams at FLOOD_RATE_HZ per target for
FLOOD_S to the plant's offboard port and to the app's port, starting once the trajectory phase runs. Pass: the
flight completes, or fails safe without ground contact, and the summary says which (the exit status and the
outcome line agree). Recorded: the rate the burners reached, how many of the app's setpoints the plant missed
(its offboard link's sequence gaps: loopback loses nothing else, so these are the flood's), and whether each socket
was connected to its partner when the flood began (/proc/net/udp's remote address: the kernel then drops the junk
before it reaches a receive buffer).
"""
from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from reliability_harness import FAST_LAND, REPO, start_flight

from offboard.flight.core.flight_types import EXIT_DIVERGED, EXIT_GROUND, EXIT_LOST, EXIT_OK

FLOOD_RATE_HZ = 50_000           # junk datagrams per second per target (issue 17's figure)
FLOOD_S = 5.0
BURNERS_PER_TARGET = 2           # one Python process reaches about 50,000/s alone on this machine: two share it
FLIGHT = ["--trajectory", "hover:z=1", "--duration", "10"]        # the default controller and --mode actuator
RATE_HZ = 250                    # the app's default setpoint rate


def udp_remote(port: int) -> str | None:
    """'HOST:PORT' a UDP socket bound to local `port` is connected to, None if unconnected (/proc/net/udp)."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        local, remote = line.split()[1:3]
        if int(local.split(":")[1], 16) == port:
            addr, rport = remote.split(":")
            if int(rport, 16) == 0:
                return None
            return f"{socket.inet_ntoa(struct.pack('<I', int(addr, 16)))}:{int(rport, 16)}"
    return None


def start_burners(ports: list[int]) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, str(REPO / "tests" / "burners.py"), "flood", f"127.0.0.1:{port}",
                              str(FLOOD_RATE_HZ / BURNERS_PER_TARGET), str(FLOOD_S)],
                             stdout=subprocess.PIPE, text=True)
            for port in ports for _ in range(BURNERS_PER_TARGET)]


def test_a_foreign_flood_of_both_ports_mid_flight_completes_or_fails_safe(tmp_path, reliability):
    case = "security/foreign-flood"
    reliability.case(case, family="security", title=f"{FLOOD_RATE_HZ:,} junk datagrams/s for {FLOOD_S:g} s from "
                                                    "other local ports to the plant's offboard port and to the "
                                                    "app's, mid-hover, real time, --mode actuator",
                     expectation="the flight completes, or fails safe without ground contact, and says which",
                     figure="app setpoints the plant missed", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, FLIGHT, lockstep=False)
    burners: list[subprocess.Popen] = []
    try:
        if flight.app.out.wait(r"\] track: ") is None:          # the machine, not the flood: no fair chance
            rc = flight.app.wait()
            pytest.skip(f"the flight ended (exit {rc}) before the flood began: "
                        f"{flight.app.err.text.strip().splitlines()[-1:]}")
        connected = {"plant offboard": udp_remote(flight.plant.port), "app": udp_remote(flight.plant.app_port)}
        burners = start_burners([flight.plant.port, flight.plant.app_port])
        reports = [json.loads(b.communicate(timeout=60)[0]) for b in burners]
        rc, down, prc, stats = flight.fly_to_end()
    finally:
        for b in burners:
            b.kill()
            b.wait()
        flight.close()
    sent = [sum(r["sent"][0] for r in reports[k::2]) for k in range(2)]   # per target: plant, app
    wall = max(r["wall_s"] for r in reports)
    offboard = stats["links"]["offboard"]
    missed = offboard["link"]["lost"]
    out = flight.app.out.text
    honest = ((rc == EXIT_OK and "flight complete" in out)
              or (rc in (EXIT_DIVERGED, EXIT_LOST) and "flight complete" not in out))
    checks = {
        "both sockets connected before the flood": all(connected.values()),
        "completed or failed safe, no ground contact": rc != EXIT_GROUND and down and prc == 0
                                                       and not re.search(r"outcome: (ground contact|hard landing)", out),
        "summary agrees with the exit status": honest,
        "no junk reached the plant's parser": offboard["link"]["junk"] == 0,
    }
    note = (f"exit {rc}; sent {sent[0]:,} to the plant, {sent[1]:,} to the app in {wall:.2f} s "
            f"({sent[0] / wall:,.0f}/s and {sent[1] / wall:,.0f}/s, {2 * BURNERS_PER_TARGET} burners; loaded "
            f"machine); plant missed {missed} of ~{RATE_HZ * FLOOD_S:.0f} setpoints in the flood, accepted "
            f"{stats['server']['setpoints_accepted']} in all; foreign datagrams seen by the plant "
            f"{offboard['endpoint']['foreign_ignored']}; connected: {connected}")
    failed = [k for k, v in checks.items() if not v]
    if failed:
        note += f"; failed: {failed}; app: {flight.app.err.text.strip()[-300:]}"
    reliability.run(case, not failed, missed, note)
    assert not failed, (failed, note, flight.app.text[-600:])
