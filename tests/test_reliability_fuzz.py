"""Bad input on the wire (issue 9): 100,000 fuzzed datagrams at the plant's port and 100,000 at the app's, while the
two fly a real-time hover through a relay; plus hypothesis properties of the signed codec.

The relay is a UDP man in the middle on loopback: the plant and the app both latch it as their partner (the first
sender), it forwards each way and injects the fuzz into either direction from the latched address, so every
fuzzed datagram reaches the receiver's MAVLink parser (a third address would be dropped by the partner latch before
it, see test_reliability_security.py). After each burst it waits until the kernel queue of the receiving socket is
empty (/proc/net/udp), so nothing is lost unseen in a full socket buffer; the kernel's drop counter of both sockets
must stay 0. Inputs per kind: random bytes, valid frames cut short, valid frames with a wrong CRC, unknown message
ids, oversized datagrams, valid frames with wrong target (or source) ids, and valid frames with out-of-range enum
values. Afterwards: no crash (both exit as they should), no hang (the flight completes), every input counted.
"""
from __future__ import annotations

import random
import select
import signal
import socket
import struct
import threading
import time
from pathlib import Path

from hypothesis import given, settings, strategies as st
from plant_harness import free_udp_ports
from reliability_harness import FAST_LAND, HANG_S, App, GroundStation, Plant

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as C
from mavlink_bridge.link import MAX_DATAGRAM_LEN, Link
from mavlink_bridge.signing import Signer, now_timestamp
from offboard.flight.core.flight_types import EXIT_INTERRUPTED

N_FUZZ = 100_000
# A burst, then wait until the receiver has read it: the kernel charges a loopback datagram about 1.3 KB plus twice
# its length to the receive buffer (measured with /proc/net/udp), so a burst stays within half the default buffer
# (net.core.rmem_default, 208 KB) whatever the mix.
BURST_CHARGE = 100_000


def _charge(data: bytes) -> int:
    return 1280 + 2 * len(data)
KINDS = ("random", "truncated", "bad_crc", "unknown_id", "oversized", "wrong_ids", "bad_enum")
NAN = float("nan")


def udp_socket_state(port: int) -> tuple[int, int] | None:
    """(rx_queue bytes, drops) of the local UDP socket bound to `port` on 127.0.0.1, from /proc/net/udp."""
    want = f"0100007F:{port:04X}"
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[1] == want:
            return int(f[4].split(":")[1], 16), int(f[12])
    return None


def wait_drained(port: int, timeout: float = 10.0) -> None:
    """Until the socket on `port` has read everything queued for it (a kernel-level "received" signal)."""
    deadline = time.monotonic() + timeout
    while (state := udp_socket_state(port)) is not None and state[0] > 0:
        if time.monotonic() > deadline:
            raise AssertionError(f"udp port {port}: receive queue not drained ({state[0]} bytes)")
        time.sleep(0.0005)


def _unknown_id_frame(rng: random.Random) -> bytes:
    msgid = rng.randrange(60000, 2 ** 24)
    payload = rng.randbytes(4)
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.getrandbits(8), 1, 1, msgid & 0xFFFF,
                         msgid >> 16)
    return header + payload + rng.randbytes(2)


def plant_valid_frames(link: Link, rng: random.Random, kind: str) -> bytes:
    """Well-formed frames to the plant: for another system or component, or with values no PX4 enum has."""
    if kind == "wrong_ids":
        ts, tc = rng.choice([(7, 1), (1, 9), (250, 250)])
        msg = rng.choice([
            mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196], target_system=ts, target_component=tc),
            mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], target_system=ts, target_component=tc),
            mm.set_attitude_target(target_system=ts, target_component=tc, thrust=1.0),
            mm.param_set("COM_OF_LOSS_T", 0.1, target_system=ts, target_component=tc)])
    else:
        msg = rng.choice([
            mm.command_long(rng.choice([31337, 65535, 0]), [rng.uniform(-1e3, 1e3)], target_system=1,
                            target_component=1),
            mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [rng.choice([2.0, -1.0, 7.0, NAN])],
                            target_system=1, target_component=1),
            mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, rng.choice([200, 13, 255]), 0], target_system=1,
                            target_component=1),
            mm.command_long(C.MAV_CMD_SET_MESSAGE_INTERVAL, [rng.choice([70000, 99999, NAN]), 1000],
                            target_system=1, target_component=1),
            mm.set_attitude_target(target_system=1, target_component=1, thrust=rng.choice([5.0, -1.0, NAN])),
            mm.set_position_target_local_ned(target_system=1, target_component=1, type_mask=0x9F8,
                                             position_ned=(0, 0, -1), coordinate_frame=200),
            mm.set_actuator_control_target(target_system=1, target_component=1, controls=[0] * 8, group_mlx=7),
            mm.param_request_read("NO_SUCH_PARAM", target_system=1, target_component=1),
            mm.param_set("COM_OBL_RC_ACT", 99.0, target_system=1, target_component=1)])
    return link.encode(msg)


def app_valid_frames(vehicle: Link, other: Link, rng: random.Random, kind: str) -> bytes:
    """Well-formed frames to the app: from another system (the app follows only its vehicle), or from the vehicle's
    ids with values no PX4 sends (unknown frames, stale or non-finite samples, ACKs of commands never sent)."""
    if kind == "wrong_ids":
        msg = rng.choice([
            mm.heartbeat(mav_type=250, autopilot=C.MAV_AUTOPILOT_PX4, base_mode=0xFF, custom_mode=0xFFFFFFFF),
            mm.command_ack(C.MAV_CMD_COMPONENT_ARM_DISARM, C.MAV_RESULT_ACCEPTED, target_system=245,
                           target_component=190),
            mm.extended_sys_state(landed_state=C.MAV_LANDED_STATE_ON_GROUND),
            mm.odometry(time_usec=2 ** 62, position_ned=(50, 50, -50), q_ned_frd=(1, 0, 0, 0),
                        velocity_ned=(9, 9, 9), rates_frd=(1, 1, 1))])
        return other.encode(msg)
    msg = rng.choice([
        mm.odometry(time_usec=rng.randrange(0, 1000), position_ned=(1, 2, 3), q_ned_frd=(1, 0, 0, 0),
                    velocity_ned=(0, 0, 0), rates_frd=(0, 0, 0)),
        mm.odometry(time_usec=2 ** 62, position_ned=(NAN, 0, 0), q_ned_frd=(1, 0, 0, 0), velocity_ned=(0, 0, 0),
                    rates_frd=(0, 0, 0)),
        mm.odometry(time_usec=2 ** 62, position_ned=(0, 0, 0), q_ned_frd=(0, 0, 0, 0), velocity_ned=(0, 0, 0),
                    rates_frd=(0, 0, 0)),
        mm.odometry(time_usec=2 ** 62, position_ned=(0, 0, 0), q_ned_frd=(1, 0, 0, 0), velocity_ned=(0, 0, 0),
                    rates_frd=(0, 0, 0), frame_id=rng.choice([0, 200, 12])),
        mm.highres_imu(time_usec=2 ** 62, acc_frd=(NAN, 0, 0), gyro_frd=(0, float("inf"), 0)),
        mm.command_ack(rng.choice([31337, 65000]), rng.choice([200, 255]), target_system=245, target_component=190)])
    return vehicle.encode(msg)


def fuzz_inputs(seed: int, n: int, valid) -> list[tuple[str, bytes]]:
    """n (kind, datagram) pairs, the kinds in turn; `valid(rng, kind)` builds the well-formed ones."""
    rng = random.Random(seed)
    good = [Link(1, 1).encode(m) for m in (
        mm.heartbeat(), mm.highres_imu(time_usec=1, acc_frd=(0, 0, -9.8), gyro_frd=(0, 0, 0)),
        mm.set_attitude_target(target_system=1, target_component=1, thrust=0.5), mm.statustext("fuzz"),
        mm.command_long(400, [1], target_system=1, target_component=1))]
    out = []
    for k in range(n):
        kind = KINDS[k % len(KINDS)]
        frame = rng.choice(good)
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 300))
        elif kind == "truncated":
            data = frame[:rng.randrange(1, len(frame))]
        elif kind == "bad_crc":
            pos = len(frame) - rng.randrange(1, 3)
            data = frame[:pos] + bytes((frame[pos] ^ (1 + rng.getrandbits(7)),)) + frame[pos + 1:]
        elif kind == "unknown_id":
            data = _unknown_id_frame(rng)
        elif kind == "oversized":
            data = frame + rng.randbytes(MAX_DATAGRAM_LEN + rng.randrange(1, 500))
        else:
            data = valid(rng, kind)
        out.append((kind, data))
    return out


class Relay(threading.Thread):
    """Forwards plant <-> app (each latches this relay as its partner) and counts what it forwarded."""

    def __init__(self, plant_port: int, app_port: int, plant_side: socket.socket) -> None:
        super().__init__(daemon=True)
        self.plant_addr, self.app_addr = ("127.0.0.1", plant_port), ("127.0.0.1", app_port)
        self.to_plant_sock = plant_side                       # bound on the plant's remote port
        self.to_app_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_app_sock.bind(("127.0.0.1", 0))
        self.forwarded = {"to_plant": 0, "to_app": 0}
        self.stop = threading.Event()

    def run(self) -> None:
        socks = [self.to_plant_sock, self.to_app_sock]
        while not self.stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.1)
            for s in ready:
                data = s.recv(65535)
                if s is self.to_plant_sock:                   # from the plant
                    self.to_app_sock.sendto(data, self.app_addr)
                    self.forwarded["to_app"] += 1
                else:                                         # from the app
                    self.to_plant_sock.sendto(data, self.plant_addr)
                    self.forwarded["to_plant"] += 1

    def inject(self, fuzz: list[tuple[str, bytes]], sock: socket.socket, addr, port: int) -> None:
        charge = 0
        for _, data in fuzz:
            if charge + _charge(data) > BURST_CHARGE:
                wait_drained(port)
                charge = 0
            sock.sendto(data, addr)
            charge += _charge(data)
        wait_drained(port)


def test_100k_fuzzed_datagrams_at_each_process_mid_flight(tmp_path, reliability):
    plant_link, vehicle_link, other_link = Link(245, 190), Link(1, 1), Link(42, 1)
    to_plant = fuzz_inputs(1, N_FUZZ, lambda rng, kind: plant_valid_frames(plant_link, rng, kind))
    to_app = fuzz_inputs(2, N_FUZZ, lambda rng, kind: app_valid_frames(vehicle_link, other_link, rng, kind))

    gcs = GroundStation()
    plant = Plant(tmp_path, {"params": FAST_LAND}, gcs_remote_port=gcs.port)
    side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    side.bind(("127.0.0.1", plant.app_port))                  # the plant's remote port: the relay, not the app
    (app_port,) = free_udp_ports(1)
    relay = Relay(plant.port, app_port, side)
    relay.start()
    plant.start()
    app = App(app_port, "--trajectory", "hover:z=1", "--duration", "300").start()
    try:
        assert app.out.wait(r"\] track: ", timeout=HANG_S), app.text
        injectors = [threading.Thread(target=relay.inject, args=(to_plant, relay.to_plant_sock, relay.plant_addr,
                                                                 plant.port)),
                     threading.Thread(target=relay.inject, args=(to_app, relay.to_app_sock, relay.app_addr,
                                                                 app_port))]
        t_fuzz = time.monotonic()
        drops0 = {"plant": udp_socket_state(plant.port)[1], "app": udp_socket_state(app_port)[1]}
        for t in injectors:
            t.start()
        for t in injectors:
            t.join()
        states = {"plant": udp_socket_state(plant.port), "app": udp_socket_state(app_port)}
        assert None not in states.values(), f"a process closed its socket during the fuzz: {app.text[-2000:]}"
        drops = {name: states[name][1] - drops0[name] for name in states}
        t_fuzz = time.monotonic() - t_fuzz
        forwarded_at_sigint = relay.forwarded["to_app"]
        app.proc.send_signal(signal.SIGINT)          # the fuzz is over: Ctrl-C lands and disarms
        rc = app.wait()
        forwarded_at_exit = relay.forwarded["to_app"]
        landed = gcs.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
    finally:
        relay.stop.set()
        relay.join()
        prc, stats = plant.stop()
        gcs.close()
        side.close()
        relay.to_app_sock.close()
    link, server = stats["links"]["offboard"]["link"], stats["server"]
    app_link = app.link()
    counts = {k: sum(1 for kind, _ in to_plant if kind == k) for k in KINDS}
    plant_counted = link["datagrams_in"] == relay.forwarded["to_plant"] + N_FUZZ
    checks = {
        "plant alive, clean exit": prc == 0,
        "flight went on, landed on Ctrl-C": rc == EXIT_INTERRUPTED and landed,
        "no kernel drops": drops == {"plant": 0, "app": 0},
        "plant counted every datagram": plant_counted,
        "plant: every bad frame in its counter": (link["crc_failures"] >= counts["bad_crc"]
                                                  and link["truncated"] >= counts["truncated"]
                                                  and link["unknown_ids"] >= counts["unknown_id"]
                                                  and link["oversized"] == counts["oversized"]),
        "plant: wrong targets ignored": server["wrong_target"] >= counts["wrong_ids"],
        "plant: no handler error": server["handler_errors"] == 0,
        # everything sent before the Ctrl-C was read (no kernel drops, the app reads on through its landing);
        # what the plant sent after the app's exit never arrived
        "app: every datagram counted": (N_FUZZ + forwarded_at_sigint <= app_link.get("datagrams", 0)
                                        <= N_FUZZ + forwarded_at_exit),
        "app: every bad one dropped": app_link.get("invalid", 0) >= N_FUZZ * 5 // len(KINDS),
    }
    note = (f"{t_fuzz:.1f} s of fuzz, kernel drops {drops}; plant link {link['datagrams_in']} datagrams, {link['crc_failures']} CRC, {link['truncated']} "
            f"truncated, {link['unknown_ids']} unknown ids, {link['oversized']} oversized, {server['wrong_target']} "
            f"wrong targets, {server['commands_unsupported']} unsupported, {server['setpoints_refused']} refused "
            f"setpoints; app {app_link}")
    for name, side_ok in (("plant", [v for k, v in checks.items() if "app" not in k]),
                          ("app", [v for k, v in checks.items() if "plant" not in k])):
        case = f"fuzz/mavlink-{name}"
        reliability.case(case, family="fuzz", title=f"{N_FUZZ:,} fuzzed datagrams at the {name}'s port, mid-flight",
                         expectation="no crash, no hang, every input counted; the flight completes",
                         figure="inputs", unit="inputs")
        reliability.run(case, all(side_ok), N_FUZZ, note if name == "plant" else f"app summary {app_link}")
    assert all(checks.values()), {k: v for k, v in checks.items() if not v} | {"note": note, "app": app.text}


# --- properties of the signed codec (tests/test_bridge_codec.py has the unsigned round trips) --------------------
KEY = bytes(range(32))
SIGNED_MESSAGES = [mm.heartbeat(), mm.command_long(400, [1], target_system=1, target_component=1),
                   mm.set_attitude_target(target_system=1, target_component=1, thrust=0.5),
                   mm.set_actuator_control_target(target_system=1, target_component=1, controls=[0.1] * 8),
                   mm.odometry(time_usec=5, position_ned=(1, 2, 3), q_ned_frd=(1, 0, 0, 0), velocity_ned=(0, 0, 0),
                               rates_frd=(0, 0, 0))]


def _signed_pair() -> tuple[Link, Link]:
    t = now_timestamp()
    return Link(1, 1, signer=Signer(KEY, link_id=2, timestamp=t)), Link(245, 190, signer=Signer(KEY, timestamp=t))


def _delivered(items: list) -> list:
    return [m for m in items if hasattr(m, "get_type")]          # messages, not link events


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SIGNED_MESSAGES), st.data())
def test_any_change_to_a_signed_frame_is_refused_and_counted(msg, data):
    tx, rx = _signed_pair()
    frame = bytearray(tx.encode(msg))
    pos = data.draw(st.integers(1, len(frame) - 1), label="byte")       # the magic byte only moves the scan
    frame[pos] ^= data.draw(st.integers(1, 255), label="xor")
    assert _delivered(rx.receive_datagram(bytes(frame))) == []
    assert rx.stats.errors == 1 or (rx.stats.errors > 1 and pos <= 3)   # a changed length may leave junk too


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from(SIGNED_MESSAGES), min_size=1, max_size=20), st.data())
def test_signed_frames_arrive_once_and_every_replay_is_refused(msgs, data):
    tx, rx = _signed_pair()
    frames = [tx.encode(m) for m in msgs]
    for m, f in zip(msgs, frames):
        assert [got.get_type() for got in rx.receive_datagram(f)] == [m.get_type()]
    assert _delivered(rx.receive_datagram(data.draw(st.sampled_from(frames), label="replayed"))) == []
    assert rx.stats.replayed + rx.stats.duplicates == 1 and rx.stats.messages_received == len(frames)
