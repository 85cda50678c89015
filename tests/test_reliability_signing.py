"""Signing across links and against the clock (issue 17, case 2), with real signed plant and app processes.

The attacker sniffs loopback and spoofs source addresses (AF_PACKET and raw sockets, as in
test_reliability_security.py); without CAP_NET_RAW these cases skip. What the issue reproduced, each refused here:
221 signed setpoints sniffed on the offboard link and replayed to the ground-station port; a signed Land command
replayed in a later flight; frames signed 120 s ago, on both links; the plant's own signed HEARTBEAT (sniffed on its
ground-station link, disarmed) sent to the app under the plant's address.
"""
from __future__ import annotations

import re
import socket
import time

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge import write_key
from mavlink_bridge.codec import mavlink as C
from mavlink_bridge.link import Link
from mavlink_bridge.signing import Signer, now_timestamp
from reliability_harness import FAST_LAND, HANG_S, App, GroundStation, Plant, start_flight
from test_reliability_security import KEY, SEND_PAUSE_S, Sniffer, _can_raw, spoof, taken_over

pytestmark = pytest.mark.skipif(_can_raw() is not None, reason=str(_can_raw()))
SNIFFED_SETPOINTS = 221         # the count
OLD_S = 120.0                   # the stale frames: signed two minutes ago


def _signed_config(tmp_path) -> tuple[dict, list[str]]:
    key = tmp_path / "key.hex"
    write_key(key, KEY)
    return {"params": FAST_LAND, "mavlink": {"signing_key": str(key)}}, ["--signing-key", str(key)]


def _past(seconds: float):
    return lambda: now_timestamp() - int(seconds * 100_000)


def _old_frames(n: int) -> list[bytes]:
    """Frames a key holder signed OLD_S ago: zero-thrust setpoints and a forced disarm, from the app's ids."""
    old = Link(245, 190, signer=Signer(KEY, clock=_past(OLD_S)))
    msgs = [mm.set_attitude_target(target_system=1, target_component=1, thrust=0.0),
            mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196], target_system=1, target_component=1)]
    return [old.encode(msgs[k % 2]) for k in range(n)]


def _invalid(app_text: str) -> int:
    m = re.search(r"(\d+) dropped as invalid", app_text)
    return int(m.group(1)) if m else -1


def test_cross_link_stale_and_other_link_replays_are_refused(tmp_path, reliability):
    config, app_args = _signed_config(tmp_path)
    flight = start_flight(tmp_path, config, [*app_args, "--trajectory", "hover:z=1", "--duration", "25"],
                          lockstep=True)
    plant, app_port = flight.plant, flight.plant.app_port
    offboard_sniffer = Sniffer(app_port, plant.port)
    gcs_sniffer = Sniffer(plant.gcs_port, flight.gcs.port)
    offboard_sniffer.start()
    gcs_sniffer.start()
    raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    # from the ground station's own socket, the one the plant's GCS link talks to: past the latch, as from a
    # ground station that relays (or a process that took the unclaimed port first); only signing can refuse
    attacker = flight.gcs.conn.port
    sent = {}
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        # the plant's HEARTBEATs on its ground-station link: signed with link id 1; the first ones say disarmed
        heartbeats = [d for d in gcs_sniffer.captured[(plant.gcs_port, flight.gcs.port)] if d[7:10] == b"\0\0\0"]
        setpoints = offboard_sniffer.captured[(app_port, plant.port)][-SNIFFED_SETPOINTS:]
        assert len(setpoints) == SNIFFED_SETPOINTS and heartbeats, "nothing sniffed"
        for d in setpoints:                               # replayed to the unclaimed ground-station port
            attacker.sendto(d, ("127.0.0.1", plant.gcs_port))
            time.sleep(SEND_PAUSE_S)
        sent["setpoints to gcs"] = len(setpoints)
        old = _old_frames(40)
        for d in old:
            attacker.sendto(d, ("127.0.0.1", plant.gcs_port))
            spoof(raw, app_port, plant.port, d)          # as if from the app itself
            time.sleep(SEND_PAUSE_S)
        sent["old to each link"] = len(old)
        for d in heartbeats[:10] * 4:                     # to the app, as if from the plant's offboard port
            spoof(raw, plant.port, app_port, d)
            time.sleep(SEND_PAUSE_S)
        sent["gcs heartbeats to app"] = min(len(heartbeats), 10) * 4
        rc, landed, _, stats = flight.fly_to_end()
    finally:
        raw.close()
        offboard_sniffer.close()
        gcs_sniffer.close()
    gcs, offboard = stats["links"]["gcs"]["link"], stats["links"]["offboard"]["link"]
    checks = {
        "flight completed, no take-over": rc == 0 and landed and not taken_over(flight.app.out.text),
        "gcs port: sniffed setpoints refused": gcs["wrong_link"] + gcs["replayed"] >= sent["setpoints to gcs"],
        "gcs port: nothing accepted": gcs["messages_received"] == 0,
        "both links: old frames stale": gcs["stale"] >= sent["old to each link"] <= offboard["stale"],
        "app: gcs-link heartbeats refused": _invalid(flight.app.out.text) >= sent["gcs heartbeats to app"],
    }
    for case, title, names in (
            ("security/signing-cross-link", f"{SNIFFED_SETPOINTS} signed setpoints sniffed on the offboard link "
                                            "replayed to the ground-station port", checks),
            ("security/signing-stale", f"frames signed {OLD_S:.0f} s ago to both links", checks),
            ("security/signing-heartbeat-other-link", "the plant's signed ground-station HEARTBEAT (disarmed) "
                                                      "sent to the app from the plant's address", checks)):
        reliability.case(case, family="security", title=title,
                         expectation="refused and counted (wrong_link, replayed, stale); the signed flight completes",
                         figure="attack datagrams", unit="count")
    reliability.run("security/signing-cross-link", all(checks[k] for k in list(checks)[:3]),
                    sent["setpoints to gcs"], f"gcs link: wrong_link {gcs['wrong_link']}, replayed {gcs['replayed']}")
    reliability.run("security/signing-stale", checks["both links: old frames stale"] and checks[
        "flight completed, no take-over"], 2 * sent["old to each link"],
                    f"stale: gcs {gcs['stale']}, offboard {offboard['stale']}")
    reliability.run("security/signing-heartbeat-other-link", checks["app: gcs-link heartbeats refused"] and checks[
        "flight completed, no take-over"], sent["gcs heartbeats to app"],
                    f"app: {_invalid(flight.app.out.text)} dropped as invalid")
    assert all(checks.values()), (checks, rc, landed, sent, gcs, offboard, flight.app.text)


def test_a_signed_land_command_replayed_in_a_later_flight_is_refused(tmp_path, reliability):
    """Flight 1: a ground station with the key commands Land (a legitimate take-over, exit 4). Flight 2 on the same
    plant: that very datagram, replayed to the ground-station port and (spoofed) to the offboard port, is refused."""
    case = "security/signing-land-replayed"
    reliability.case(case, family="security", title="a signed Land command from a ground station replayed in a "
                                                    "later flight, to both ports",
                     expectation="refused (replayed on its own link, wrong_link on the other); flight 2 completes",
                     figure="replayed datagrams", unit="count")
    config, app_args = _signed_config(tmp_path)
    config["lockstep"] = {"enabled": True}
    station = GroundStation()
    plant = Plant(tmp_path, config, gcs_remote_port=station.port).start()
    gcs_link = Link(255, 190, signer=Signer(KEY))
    fly = [*app_args, "--lockstep", "--trajectory", "hover:z=1", "--duration", "20"]
    raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    try:
        first = App(plant.app_port, *fly, peer=plant.port).start()
        assert first.out.wait(r"\] track: "), first.text
        # signed when sent: a frame signed at the start of the test may be older than 60 s here on a busy machine
        land = gcs_link.encode(mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], target_system=1,
                                               target_component=1))
        station.conn.port.sendto(land, ("127.0.0.1", plant.gcs_port))
        rc1 = first.wait()
        assert station.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
        second = App(plant.app_port, *fly, peer=plant.port).start()
        assert second.out.wait(r"\] track: "), second.text
        for _ in range(10):
            station.conn.port.sendto(land, ("127.0.0.1", plant.gcs_port))
            spoof(raw, plant.app_port, plant.port, land)
            time.sleep(SEND_PAUSE_S)
        rc2 = second.wait()
        landed = station.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
    finally:
        raw.close()
        _, stats = plant.stop()
        station.close()
    gcs, offboard = stats["links"]["gcs"]["link"], stats["links"]["offboard"]["link"]
    ok = (rc1 == 4 and rc2 == 0 and landed and not taken_over(second.out.text)
          and gcs["replayed"] >= 10 and offboard["wrong_link"] >= 10)
    reliability.run(case, ok, 20, f"flight 1 exit {rc1}, flight 2 exit {rc2}; gcs replayed {gcs['replayed']}, "
                                  f"offboard wrong_link {offboard['wrong_link']}")
    assert ok, (rc1, rc2, gcs, offboard, second.text)
