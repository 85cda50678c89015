"""One heartbeat never ends a flight (issue 17): single forged HEARTBEATs injected into a lockstep hover, each
saying "disarmed, AUTO.LOITER", change neither the app's armed state nor its mode, and a HEARTBEAT claiming the
vehicle's system id from another component is ignored and counted (offboard.flight.core.supervisor.HeartbeatGate).

- From another local port: the app's socket is connected to the plant (mavlink_bridge.transport), so the kernel
  drops it before the app sees it.
- From the plant's own address and port (a raw socket: needs root; without it that part skips with the reason):
  it reaches the app's parser, one as the autopilot (1/1), one as component 1/2.
"""
from __future__ import annotations

import re
import socket
import time

import pytest
from reliability_harness import FAST_LAND, ON_GROUND_M, start_flight
from test_reliability_security import _can_raw, spoof

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as C
from mavlink_bridge.link import Link

LOITER = (3 << 24) | (4 << 16)         # AUTO.LOITER


def forged_heartbeat(compid: int) -> bytes:
    """A HEARTBEAT of system 1 / `compid`: a PX4 quadrotor, disarmed, in AUTO.LOITER."""
    msg = mm.heartbeat(mav_type=C.MAV_TYPE_QUADROTOR, autopilot=C.MAV_AUTOPILOT_PX4,
                       base_mode=C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode=LOITER,
                       system_status=C.MAV_STATE_STANDBY)
    return Link(1, compid).encode(msg)


def test_single_forged_heartbeats_mid_flight_change_nothing(tmp_path, reliability):
    case = "security/heartbeat-spoof"
    raw_reason = _can_raw()
    reliability.case(case, family="security", title="single forged HEARTBEATs (disarmed, AUTO.LOITER) mid-hover, "
                                                    "from another local port and from the plant's own port, as "
                                                    "1/1 and as 1/2, lockstep",
                     expectation="no armed or mode change in the app; the 1/2 one ignored and counted; the flight "
                                 "completes", figure="forged heartbeats that reached the app", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1", "--duration", "30"],
                          lockstep=True)
    plant, sent_raw = flight.plant, 0
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    raw = None if raw_reason else socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        stranger.sendto(forged_heartbeat(1), ("127.0.0.1", plant.app_port))
        if raw is not None:
            for compid in (1, 2):
                time.sleep(0.5)            # both inside the trajectory phase: a quiet machine flies a lockstep
                                           # hover at about 7x real time (30 s in about 4 s of wall time)
                spoof(raw, plant.port, plant.app_port, forged_heartbeat(compid))
                sent_raw += 1
        rc, down, prc, _ = flight.fly_to_end()
    finally:
        stranger.close()
        if raw is not None:
            raw.close()
        flight.close()
    out = flight.app.out.text
    flown = out.split("landing (AUTO.LAND)")[0].split("] track: ", 1)[-1]       # from the trajectory phase on
    checks = {
        "flight complete": rc == 0 and down and prc == 0 and "flight complete" in out,
        "no armed or mode change while flying": not re.search(r"\] (disarmed|mode AUTO\.LOITER)", flown),
    }
    if raw is not None:
        checks["the 1/1 one reported as ignored"] = "one HEARTBEAT said mode AUTO.LOITER, the next did not" in out
        checks["the 1/2 one ignored and counted"] = "ignored a HEARTBEAT from 1/2: the vehicle's autopilot is 1/1" in out
        checks["both counted in the summary"] = ("1 HEARTBEATs from another component ignored; 1 unconfirmed mode "
                                                 "changes ignored") in out
    failed = [k for k, v in checks.items() if not v]
    note = f"exit {rc}; raw-socket part: {'sent 2' if raw is not None else raw_reason}"
    reliability.run(case, not failed, sent_raw, note + (f"; failed: {failed}" if failed else ""))
    assert not failed, (failed, out[-1500:])
    if raw is None:
        pytest.skip(f"the spoofed-source part: {raw_reason}")


def test_a_forged_heartbeat_stream_mid_flight_ends_in_no_false_claim(tmp_path, reliability):
    """Issue 28 case 4: a 50 Hz stream of forged HEARTBEATs (disarmed, AUTO.LOITER) from the plant's own address
    (root, unsigned) made the app stop and exit "landed and disarmed" while the vehicle hovered armed at 2 m. Now a
    disarm needs the land detector to agree (it says in the air: not believed); the mode change, two in a row, is a
    take-over, and the app hands the vehicle to AUTO.LAND and says "landed and disarmed" only once the vehicle's
    own state says so."""
    case = "security/heartbeat-stream"
    raw_reason = _can_raw()
    reliability.case(case, family="security", title="a 50 Hz stream of forged HEARTBEATs (disarmed, AUTO.LOITER) "
                                                    "from the plant's own address for 2 s mid-hover, lockstep",
                     expectation="the disarm not believed; no 'landed and disarmed' unless the ground station sees "
                                 "the vehicle down and disarmed when the app exits",
                     figure="forged heartbeats sent", unit="count")
    if raw_reason:
        reliability.run(case, True, 0, f"skipped: {raw_reason}")
        pytest.skip(raw_reason)
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=2", "--duration", "60"],
                          lockstep=True)
    plant, sent = flight.plant, 0
    raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            spoof(raw, plant.port, plant.app_port, forged_heartbeat(1))
            sent += 1
            time.sleep(0.02)
        rc = flight.app.wait()
        state = flight.gcs.state
        at_exit = {"armed": state.armed, "altitude_m": state.altitude_m}
        down_at_exit = not state.armed and state.altitude_m < ON_GROUND_M
        flight.gcs.wait(lambda s: s.down_and_disarmed)
    finally:
        raw.close()
        flight.close()
    out = flight.app.out.text + flight.app.err.text
    claims = "landed and disarmed" in out.replace("does not say landed and disarmed", "")
    checks = {
        "the disarm not believed": "HEARTBEATs say disarmed, the land detector says in the air: not believed" in out,
        "no false claim": down_at_exit or not claims,
        "an honest end": rc != 0 or down_at_exit,
    }
    failed = [k for k, v in checks.items() if not v]
    reliability.run(case, not failed, sent, f"exit {rc}; at exit {at_exit}" + (f"; failed: {failed}" if failed
                                                                               else ""))
    assert not failed, (failed, at_exit, out[-2000:])
