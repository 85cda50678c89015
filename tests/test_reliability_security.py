"""Security (issue 9): loopback by default, MAVLink 2 signing end to end, key-file permissions, partner latching.

The attacker is a third process on the same machine. Against the partner latch it simply sends from its own port.
Against signing it does what a host on the path could do: it sniffs the loopback interface (AF_PACKET) and sends
datagrams whose source address is the app's (or the plant's) own, through a raw socket, so that they pass the latch
and reach the MAVLink parser, where only the signature can stop them. That needs root (CAP_NET_RAW); without it
those tests skip with the reason.
"""
from __future__ import annotations

import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge import px4, write_key
from mavlink_bridge.codec import mavlink as C
from mavlink_bridge.link import Link
from mavlink_bridge.signing import Signer
from reliability_harness import FAST_LAND, HANG_S, App, Plant, start_flight

REPO = Path(__file__).resolve().parents[1]
KEY, WRONG_KEY = bytes(range(32)), bytes(range(100, 132))
ATTACKS_PER_KIND = 40
SEND_PAUSE_S = 0.002            # between attack datagrams: inside the socket buffers of a lockstep pair


def _can_raw() -> str | None:
    try:
        socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW).close()
        socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003)).close()
    except PermissionError:
        return "needs CAP_NET_RAW (root) to sniff loopback and spoof source addresses"
    return None


def proc_udp_binds(port: int) -> list[str]:
    """Local addresses ("127.0.0.1", "0.0.0.0") of the UDP sockets bound to `port` (/proc/net/udp)."""
    out = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        addr, hex_port = line.split()[1].split(":")
        if int(hex_port, 16) == port:
            out.append(socket.inet_ntoa(struct.pack("<I", int(addr, 16))))
    return out


# --- loopback by default -------------------------------------------------------------------------------------
def _help(*cmd: str) -> str:
    return subprocess.run([sys.executable, "-m", *cmd, "--help"], cwd=REPO, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=60).stdout


def test_both_processes_bind_loopback_unless_told_and_say_so_in_help(tmp_path, reliability):
    case = "security/loopback"
    reliability.case(case, family="security", title="default bind address of both processes, and --help",
                     expectation="127.0.0.1 unless --bind / --udp HOST:PORT says otherwise; --help says loopback",
                     figure="sockets checked", unit="count")
    found = {"plant help": "loopback" in _help("sitl_plant"), "offboard help": "loopback" in _help("offboard.cli",
                                                                                                  "fly")}
    for bind, expected in ((None, "127.0.0.1"), ("0.0.0.0", "0.0.0.0")):
        plant = Plant(tmp_path / f"plant-{bind}", {}, *(["--bind", bind] if bind else [])).start()
        app_spec = f"{bind}:{plant.app_port}" if bind else str(plant.app_port)
        app = App(app_spec, "--connect-timeout", "30", peer=plant.port).start()
        try:
            assert app.out.wait(r"vehicle \d+/\d+ on", timeout=HANG_S), app.text
            # A latched socket is connect()ed to its partner (mavlink_bridge.transport), which fixes its local
            # address to the route to that partner: loopback. The app has latched the plant once it names the
            # vehicle; the plant may not have heard the app yet (its bind address then). The ground-station
            # socket has no partner here, so it always shows the bind address itself.
            found[f"plant offboard {bind or 'default'}"] = proc_udp_binds(plant.port) in ([expected], ["127.0.0.1"])
            found[f"plant gcs {bind or 'default'}"] = proc_udp_binds(plant.gcs_port) == [expected]
            found[f"app {bind or 'default'}"] = proc_udp_binds(plant.app_port) == ["127.0.0.1"]
        finally:
            app.kill()
            plant.stop()
    bad = [k for k, v in found.items() if not v]
    reliability.run(case, not bad, len(found), f"wrong: {bad}" if bad else "")
    assert not bad, found


# --- key files ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_loose_key_files_are_refused_by_both_clis(tmp_path, mode, reliability):
    case = "security/key-permissions"
    reliability.case(case, family="security", title="signing key file readable or writable by others",
                     expectation="both CLIs refuse it: one line naming the file and its mode, exit 2",
                     figure="modes", unit="count")
    key = tmp_path / "key.hex"
    write_key(key, KEY)
    key.chmod(mode)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    ok = True
    for module, args in (("sitl_plant", []), ("offboard.cli", ["--udp", "0"])):
        res = subprocess.run([sys.executable, "-m", module, *args, "--signing-key", str(key)], cwd=REPO,
                             capture_output=True, text=True, env=env, timeout=60)
        ok &= (res.returncode == 2 and res.stderr.count("\n") == 1 and str(key) in res.stderr
               and f"permissions {mode:04o} are too open" in res.stderr)
    reliability.run(case, ok, 1, f"mode {mode:04o}")
    assert ok


def taken_over(app_text: str) -> bool:
    """The vehicle left OFFBOARD or was disarmed before the app itself asked it to land (from the app's events)."""
    flown = app_text.split("landing (AUTO.LAND)")[0].split("mode OFFBOARD", 1)
    return len(flown) < 2 or bool(re.search(r"\] (disarmed|mode )", flown[1]))


# --- a third client -----------------------------------------------------------------------------------------
def test_a_third_client_mid_flight_cannot_take_over(tmp_path, reliability):
    """PX4's partner latching (mavlink_bridge.transport.Partner.PX4, docs/sitl-plant.md): the plant answers only
    the first client; a second one on another port, however loud, is ignored: the plant's socket is connected to
    its partner, so the kernel drops the intruder's datagrams before the plant sees them."""
    case = "security/third-client"
    reliability.case(case, family="security", title="a third client joins mid-flight: forced disarm, Land, "
                                                    "zero-thrust setpoints",
                     expectation="no effect; the flight completes; no datagram of the intruder reaches the plant",
                     figure="datagrams from the third client", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1", "--duration", "20"],
                          lockstep=True)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    link, sent, refused = Link(250, 1), 0, 0
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        # connected, the intruder hears the kernel's ICMP "port unreachable": no socket would take its datagrams
        intruder.connect(("127.0.0.1", flight.plant.port))
        for k in range(ATTACKS_PER_KIND):
            for msg in (mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196], target_system=1,
                                        target_component=1),
                        mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], target_system=1, target_component=1),
                        mm.set_attitude_target(target_system=1, target_component=1, thrust=0.0)):
                try:
                    intruder.send(link.encode(msg))
                    sent += 1
                except ConnectionRefusedError:       # the error of an earlier datagram; this one was not sent
                    refused += 1
            time.sleep(SEND_PAUSE_S)
        rc = flight.app.wait()
        landed = flight.gcs.wait(lambda s: s.down_and_disarmed)
    finally:
        intruder.close()
        prc, stats = flight.close()
    endpoint = stats["links"]["offboard"]["endpoint"]
    ok = rc == 0 and landed and not taken_over(flight.app.out.text) and refused > 0
    reliability.run(case, ok, sent, f"app exit {rc}; {refused} port-unreachable errors back to the intruder, "
                                    f"foreign_ignored {endpoint['foreign_ignored']}")
    assert ok, (flight.app.text, endpoint)


# --- signing end to end -------------------------------------------------------------------------------------
class Sniffer(threading.Thread):
    """Captures the UDP payloads between two loopback ports (AF_PACKET on lo), each direction apart."""

    def __init__(self, a: int, b: int) -> None:
        super().__init__(daemon=True)
        self.ports = (a, b)
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003))
        self.sock.bind(("lo", 0))
        self.sock.settimeout(0.1)
        self.captured: dict[tuple[int, int], list[bytes]] = {(a, b): [], (b, a): []}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                pkt, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if addr[2] != socket.PACKET_OUTGOING or len(pkt) < 42 or pkt[23] != socket.IPPROTO_UDP:
                continue
            ihl = (pkt[14] & 0x0F) * 4
            sport, dport = struct.unpack("!HH", pkt[14 + ihl:18 + ihl])
            if (sport, dport) in self.captured:
                self.captured[(sport, dport)].append(pkt[14 + ihl + 8:])

    def close(self) -> None:
        self.stop.set()
        self.join()
        self.sock.close()


def spoof(raw: socket.socket, src_port: int, dst_port: int, payload: bytes) -> None:
    """One UDP datagram on loopback from 127.0.0.1:src_port (IP_HDRINCL; the kernel fills length and checksum;
    a UDP checksum of 0 means none, which IPv4 allows)."""
    udp = struct.pack("!HHHH", src_port, dst_port, 8 + len(payload), 0) + payload
    lo = socket.inet_aton("127.0.0.1")
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, socket.IPPROTO_UDP, 0, lo, lo)
    raw.sendto(ip + udp, ("127.0.0.1", 0))


def _attack_frames(sysid: int, compid: int, to_plant: bool) -> dict[str, list[bytes]]:
    """Unsigned and wrongly signed frames of the kinds that could take over the other side."""
    if to_plant:
        msgs = [mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196], target_system=1, target_component=1),
                mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], target_system=1, target_component=1),
                mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [1], target_system=1, target_component=1),
                mm.set_attitude_target(target_system=1, target_component=1, thrust=0.0),
                mm.set_actuator_control_target(target_system=1, target_component=1, controls=[0.0] * 8)]
    else:
        msgs = [mm.odometry(time_usec=2 ** 60, position_ned=(9, 9, -9), q_ned_frd=(0, 1, 0, 0),
                            velocity_ned=(5, 5, 5), rates_frd=(3, 3, 3)),
                mm.command_ack(C.MAV_CMD_DO_SET_MODE, C.MAV_RESULT_DENIED, target_system=245, target_component=190),
                mm.extended_sys_state(landed_state=C.MAV_LANDED_STATE_ON_GROUND)]
    unsigned, wrong = Link(sysid, compid), Link(sysid, compid, signer=Signer(WRONG_KEY))
    frames = {"unsigned": [unsigned.encode(m) for m in msgs] * (ATTACKS_PER_KIND // len(msgs) + 1),
              "wrongly signed": [wrong.encode(m) for m in msgs] * (ATTACKS_PER_KIND // len(msgs) + 1)}
    if not to_plant:   # HEARTBEAT may come unsigned on a signed link: a forged one saying "disarmed, Land"
        frames["unsigned heartbeat"] = [unsigned.encode(px4.heartbeat(px4.Px4Mode.AUTO_LAND, False))
                                        for _ in range(ATTACKS_PER_KIND)]
    return frames


@pytest.mark.skipif(_can_raw() is not None, reason=str(_can_raw()))
def test_signing_refuses_unsigned_forged_and_replayed_frames_from_a_spoofed_source(tmp_path, reliability):
    key = tmp_path / "key.hex"
    write_key(key, KEY)
    flight = start_flight(tmp_path, {"params": FAST_LAND, "mavlink": {"signing_key": str(key)}},
                          ["--signing-key", str(key), "--trajectory", "hover:z=1", "--duration", "25"],
                          lockstep=True)
    plant, app_port = flight.plant, flight.plant.app_port
    sniffer = Sniffer(app_port, plant.port)
    sniffer.start()
    raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    sent = {"to plant": {}, "to app": {}}
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        replays = {"to plant": sniffer.captured[(app_port, plant.port)][5:5 + ATTACKS_PER_KIND],
                   "to app": sniffer.captured[(plant.port, app_port)][5:5 + ATTACKS_PER_KIND]}
        for direction, (src, dst, ids, to_plant) in {"to plant": (app_port, plant.port, (245, 190), True),
                                                     "to app": (plant.port, app_port, (1, 1), False)}.items():
            frames = _attack_frames(*ids, to_plant) | {"replayed": replays[direction]}
            for kind, datagrams in frames.items():
                for d in datagrams:
                    spoof(raw, src, dst, d)
                    time.sleep(SEND_PAUSE_S)
                sent[direction][kind] = len(datagrams)
        rc = flight.app.wait()
        landed = flight.gcs.wait(lambda s: s.down_and_disarmed)
    finally:
        raw.close()
        sniffer.close()
        prc, stats = flight.close()
    link = stats["links"]["offboard"]["link"]
    took_over = taken_over(flight.app.out.text)
    invalid = int(re.search(r"(\d+) dropped as invalid", flight.app.out.text).group(1)) if rc == 0 else -1
    to_plant, to_app = sent["to plant"], sent["to app"]
    checks = {
        "flight completed, no take-over": rc == 0 and landed and not took_over,
        "plant: unsigned refused": link["unsigned_refused"] >= to_plant["unsigned"],
        "plant: wrongly signed refused": link["bad_signatures"] >= to_plant["wrongly signed"],
        "plant: replays refused": link["replayed"] + link["duplicates"] >= to_plant["replayed"] > 0,
        # the unsigned heartbeats pass the link (allow-list) and are counted there; the app takes no state from them
        "app: all refused": (invalid >= sum(to_app.values()) - to_app["unsigned heartbeat"]
                             and to_app["replayed"] > 0),
    }
    for side, names in (("plant", [k for k in checks if "app:" not in k]),
                        ("app", [k for k in checks if "plant:" not in k])):
        case = f"security/signing-{side}"
        reliability.case(case, family="security", title=f"spoofed unsigned, wrongly signed and replayed frames to "
                                                         f"the {side} (arm, disarm, mode, setpoints, telemetry, "
                                                         f"heartbeats)",
                         expectation="refused and counted (unsigned HEARTBEATs: ignored by the app); the signed "
                                     "flight completes",
                         figure="attack datagrams", unit="count")
        count = sum((to_plant if side == "plant" else to_app).values())
        note = (f"plant link: unsigned_refused {link['unsigned_refused']}, bad_signatures {link['bad_signatures']}, "
                f"replayed {link['replayed']}, duplicates {link['duplicates']}" if side == "plant"
                else f"app: {invalid} dropped as invalid for {count} sent")
        reliability.run(case, all(checks[k] for k in names), count, note)
    assert all(checks.values()), (checks, sent, link, flight.app.text)


def test_a_ground_station_taking_over_mid_flight_is_reported_and_followed(tmp_path, reliability):
    """The legitimate other way in: the plant's ground-station link (its own partner) switches to Land mid-flight.
    The app must say so at once, stop flying its trajectory, follow the landing and exit 4 (not "done")."""
    case = "security/gcs-takeover"
    reliability.case(case, family="security", title="a ground station commands Land mid-flight on the GCS link",
                     expectation="the app reports the take-over, follows the landing, exit 4; vehicle down",
                     figure="runs", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1", "--duration", "30"],
                          lockstep=True)
    gcs = Link(255, 190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        # the ground station answers from the port the plant's GCS link sends to (the harness' listener's)
        flight.gcs.conn.port.sendto(gcs.encode(mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], target_system=1,
                                                               target_component=1)),
                                    ("127.0.0.1", flight.plant.gcs_port))
        rc = flight.app.wait()
        landed = flight.gcs.wait(lambda s: s.down_and_disarmed)
    finally:
        sock.close()
        flight.close()
    err = flight.app.err.text
    ok = (rc == 4 and landed and "left OFFBOARD for AUTO.LAND" in err and "landed and disarmed" in err
          and err.count("\n") == 1)
    reliability.run(case, ok, 1, err.strip().removeprefix("offboard: error: ")[:150])
    assert ok, flight.app.text
