"""Issue 17, plant side: what a hostile local process can do through the plant's links (docs/security.md,
"Plant links"). Real plant process, real UDP; the attacker is a plain socket on its own port.

- The ground-station link not claimed by its configured peer (remote_host:gcs_remote_port) refuses flight-critical
  input: setpoints ignored, arming / mode commands ACKed DENIED, PARAM_SET answered with the unchanged value, each
  counted and reported; `--open-gcs-link` (`mavlink.open_gcs_link`) opens it.
- PARAM_REQUEST_LIST is streamed at a bounded rate: one datagram of 571 requests returns one list (issue 17
  case 4: it returned 30,263 PARAM_VALUEs).
"""
from __future__ import annotations

import socket
import time

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge import px4
from mavlink_bridge.codec import mavlink as C
from mavlink_bridge.link import Link
from reliability_harness import FAST_LAND, ON_GROUND_M, Plant, start_flight

TARGET = {"target_system": 1, "target_component": 1}


class Attacker:
    """A local process on its own UDP port that talks to one plant port and keeps what comes back."""

    def __init__(self, port: int) -> None:
        self.dest = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.link = Link(255, 190)
        self.got: list = []

    def send(self, msg) -> None:
        self.sock.sendto(self.link.encode(msg), self.dest)

    def drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            self.got += [m for m in self.link.receive_datagram(data) if hasattr(m, "get_type")]

    def of_type(self, name: str) -> list:
        return [m for m in self.got if m.get_type() == name]

    def close(self) -> None:
        self.sock.close()


def hijack_frames() -> list:
    """Issue 17 case 1: forced disarm in the air, failsafe parameters that disarm, zero motors, a 4 m drag, Land."""
    return ([mm.command_long(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, px4.ARM_FORCE_MAGIC], **TARGET),
             mm.param_set("COM_OBL_RC_ACT", 7.0, **TARGET), mm.param_set("COM_OF_LOSS_T", 0.0, **TARGET),
             mm.command_long(C.MAV_CMD_DO_SET_MODE, [1, 4, 6], **TARGET),
             mm.set_mode(target_system=1, base_mode=1, custom_mode=(6 << 24) | (4 << 16))]
            + [mm.set_actuator_control_target(controls=[0.0] * 8, **TARGET)] * 20
            + [mm.set_position_target_local_ned(type_mask=0x9F8, position_ned=(4.0, 4.0, -1.0), **TARGET)] * 20)


def test_an_unclaimed_gcs_link_refuses_flight_critical_input_and_the_flight_completes(tmp_path, reliability):
    case = "security/gcs-unclaimed-hijack"
    reliability.case(case, family="security", title="a local process on its own port sends forced disarm, "
                                                     "failsafe PARAM_SETs, zero motors, a 4 m drag and Land to the "
                                                     "unclaimed GCS port mid-flight",
                     expectation="every command DENIED, PARAM_SET unchanged, setpoints ignored, refusals counted "
                                 "and reported; the flight completes",
                     figure="position RMS", unit="m")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1", "--duration", "6"],
                          lockstep=True)
    attacker = Attacker(flight.plant.gcs_port)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        frames = hijack_frames()
        for _ in range(3):
            for msg in frames:
                attacker.send(msg)
                time.sleep(0.002)
            attacker.drain(0.3)
        rc = flight.app.wait()
        prc, stats = flight.close()
    finally:
        attacker.close()
        flight.close()
    acks = attacker.of_type("COMMAND_ACK")
    values = {m.param_id: m.param_value for m in attacker.of_type("PARAM_VALUE")}
    texts = [m.text for m in attacker.of_type("STATUSTEXT")]
    rms, _ = flight.app.tracking()
    final = stats.get("final_state", {})
    checks = {
        "every command DENIED": len(acks) == 9 and all(a.result == C.MAV_RESULT_DENIED for a in acks),
        "failsafe parameters unchanged": values.get("COM_OBL_RC_ACT") not in (None, 7.0)
                                         and values.get("COM_OF_LOSS_T") == 1.0,
        "refusal reported": any(t.startswith("Refused: gcs link unclaimed") for t in texts),
        "refusals counted": stats.get("server", {}).get("unclaimed_refused", 0) == 3 * len(frames),
        # down as the plant's own state says: the stranger latched the GCS link, so the harness' silent ground
        # station gets no telemetry (docs/security.md, "Plant links")
        "flight completes": rc == 0 and prc == 0 and "flight complete: landed and disarmed" in flight.app.text
                            and not final.get("armed", True) and final["p_enu_m"][2] < ON_GROUND_M,
        "tracking undisturbed": rms < 0.1,
    }
    reliability.run(case, all(checks.values()), rms, ", ".join(k for k, v in checks.items() if not v))
    assert all(checks.values()), ([k for k, v in checks.items() if not v], rc, prc, final, flight.app.text[-300:])


@pytest.mark.parametrize("opened", [False, True])
def test_open_gcs_link_takes_a_param_set_from_any_sender(tmp_path, opened):
    config = {"mavlink": {"open_gcs_link": True}} if opened else {}
    plant = Plant(tmp_path, config).start()
    attacker = Attacker(plant.gcs_port)
    try:
        attacker.send(mm.param_set("COM_OF_LOSS_T", 0.5, **TARGET))
        attacker.drain(1.0)
    finally:
        attacker.close()
        rc, stats = plant.stop()
    values = [m.param_value for m in attacker.of_type("PARAM_VALUE") if m.param_id == "COM_OF_LOSS_T"]
    assert values == [0.5 if opened else 1.0]
    assert stats["server"]["unclaimed_refused"] == (0 if opened else 1) and rc == 0


def test_the_configured_ground_station_takes_its_link_back_from_a_stranger(tmp_path):
    plant = Plant(tmp_path).start()
    stranger, peer = Attacker(plant.gcs_port), Attacker(plant.gcs_port)
    peer.sock.close()
    peer.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.sock.bind(("127.0.0.1", plant.gcs_remote_port))       # the address the plant's GCS link is configured for
    peer.sock.settimeout(0.05)
    try:
        stranger.send(mm.param_set("COM_OF_LOSS_T", 0.5, **TARGET))       # latches the link, refused
        stranger.drain(0.5)
        peer.send(mm.param_set("COM_OF_LOSS_T", 0.7, **TARGET))           # reclaims it, accepted
        peer.drain(1.0)
    finally:
        stranger.close()
        peer.close()
        rc, stats = plant.stop()
    assert [m.param_value for m in stranger.of_type("PARAM_VALUE")] == [1.0]
    assert [round(m.param_value, 3) for m in peer.of_type("PARAM_VALUE")] == [0.7]
    assert stats["server"]["unclaimed_refused"] == 1 and rc == 0


def test_a_datagram_of_571_param_request_lists_returns_one_list(tmp_path, reliability):
    case = "security/param-list-amplification"
    reliability.case(case, family="security", title="one 7,994-byte datagram of 571 PARAM_REQUEST_LIST frames to "
                                                     "the GCS port",
                     expectation="one parameter list streamed back (no amplification)",
                     figure="PARAM_VALUEs returned", unit="count")
    plant = Plant(tmp_path, {}).start()
    attacker = Attacker(plant.gcs_port)
    try:
        frame = attacker.link.encode(mm.param_request_list(**TARGET))
        datagram = b"".join([frame] + [attacker.link.encode(mm.param_request_list(**TARGET)) for _ in range(570)])
        assert len(datagram) == 7994
        attacker.sock.sendto(datagram, attacker.dest)
        attacker.drain(2.0)
    finally:
        attacker.close()
        rc, _ = plant.stop()
    values = attacker.of_type("PARAM_VALUE")
    count = values[0].param_count if values else 0
    ok = count > 40 and sorted(m.param_index for m in values) == list(range(count)) and rc == 0
    reliability.run(case, ok, len(values), f"{len(values)} PARAM_VALUEs for {count} parameters")
    assert ok, (len(values), count)
