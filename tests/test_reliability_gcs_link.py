"""Issue 28 case 2: binding the configured ground-station port (14550, where no ground station runs in the usual
SITL setup) must take nothing from a signed flight, a demo or a scenario run; a ground station that latches the
link mid-flight is announced in both logs. Real plant and app processes, real UDP; the attacker is a plain socket
bound on the plant's GCS remote port, i.e. it *is* the configured peer.
"""
from __future__ import annotations

import socket
import time

from mavlink_bridge import write_key
from mavlink_bridge.codec import mavlink as C
from offboard.cli.demo import plant_command
from reliability_harness import FAST_LAND, ON_GROUND_M, start_flight
from test_reliability_plant_links import Attacker, hijack_frames


def _as_the_configured_peer(port: int, peer_port: int) -> Attacker:
    """An attacker bound on `peer_port`, the plant's configured ground-station address, talking to `port`."""
    a = Attacker(port)
    a.sock.close()
    a.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.sock.bind(("127.0.0.1", peer_port))
    a.sock.settimeout(0.05)
    return a


def _hijack_mid_flight(tmp_path, config: dict, app_args: list[str]):
    """A lockstep hover; mid-flight the configured GCS peer sends forced disarm, failsafe PARAM_SETs, zero motors,
    a 4 m drag and Land three times. (app exit, plant exit, plant stats, the attacker, app output)."""
    flight = start_flight(tmp_path, {"params": FAST_LAND, **config}, ["--trajectory", "hover:z=1", "--duration", "6",
                                                                      *app_args], lockstep=True)
    flight.gcs.close()                   # the harness' listener leaves the port to the attacker
    attacker = _as_the_configured_peer(flight.plant.gcs_port, flight.plant.gcs_remote_port)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        for _ in range(3):
            for msg in hijack_frames():
                attacker.send(msg)
                time.sleep(0.002)
            attacker.drain(0.3)
        rc = flight.app.wait()
        flight.app.proc = None if flight.app.proc.poll() is not None else flight.app.proc
        prc, stats = flight.plant.stop()
    finally:
        attacker.close()
        if flight.plant.alive:
            flight.plant.stop()
    return rc, prc, stats, attacker, flight.app.text


def _completed(rc: int, prc: int, stats: dict, text: str) -> bool:
    final = stats.get("final_state", {})
    return (rc == 0 and prc == 0 and "flight complete: landed and disarmed" in text and not final.get("armed", True)
            and final["p_enu_m"][2] < ON_GROUND_M)


def test_the_configured_gcs_peer_takes_nothing_from_a_signed_flight(tmp_path, reliability):
    case = "security/gcs-peer-signed"
    reliability.case(case, family="security", title="a process bound on the ground station's port (the configured "
                                                     "peer) sends unsigned forced disarm, failsafe PARAM_SETs, zero "
                                                     "motors, a drag and Land to a signed plant mid-flight",
                     expectation="every frame refused unsigned; the flight completes",
                     figure="frames refused unsigned on the GCS link", unit="count")
    key = tmp_path / "key.hex"
    write_key(key, bytes(range(32)))
    rc, prc, stats, attacker, text = _hijack_mid_flight(tmp_path, {"mavlink": {"signing_key": str(key)}},
                                                        ["--signing-key", str(key)])
    refused = stats["links"]["gcs"]["link"]["unsigned_refused"]
    checks = {"every frame refused": refused == 3 * len(hijack_frames()),
              "nothing answered": not attacker.of_type("COMMAND_ACK") and not attacker.of_type("PARAM_VALUE"),
              "the flight completes": _completed(rc, prc, stats, text)}
    reliability.run(case, all(checks.values()), refused, ", ".join(k for k, v in checks.items() if not v))
    assert all(checks.values()), (checks, rc, prc, stats["links"]["gcs"], text[-800:])


def test_a_read_only_gcs_link_takes_nothing_from_its_configured_peer(tmp_path, reliability):
    """What `offboard demo` and `scenarios run` start their plant with (gcs_read_only), unsigned."""
    case = "security/gcs-read-only"
    reliability.case(case, family="security", title="unsigned plant with a read-only GCS link (as offboard demo "
                                                     "and scenarios run start it): the process bound on the ground "
                                                     "station's port sends the hijack mid-flight",
                     expectation="every command DENIED, PARAM_SET unchanged, setpoints ignored, each counted; the "
                                 "flight completes",
                     figure="refusals counted", unit="count")
    rc, prc, stats, attacker, text = _hijack_mid_flight(tmp_path, {"mavlink": {"gcs_read_only": True}}, [])
    acks = attacker.of_type("COMMAND_ACK")
    values = {m.param_id: m.param_value for m in attacker.of_type("PARAM_VALUE")}
    refused = stats["server"]["read_only_refused"]
    checks = {"every command DENIED": len(acks) == 9 and all(a.result == C.MAV_RESULT_DENIED for a in acks),
              "failsafe parameters unchanged": values.get("COM_OF_LOSS_T") == 1.0
                                               and values.get("COM_OBL_RC_ACT") not in (None, 7.0),
              "refusals counted": refused == 3 * len(hijack_frames()),
              "refusal reported": any(m.text.startswith("Refused: gcs link read-only")
                                      for m in attacker.of_type("STATUSTEXT")),
              "the flight completes": _completed(rc, prc, stats, text)}
    reliability.run(case, all(checks.values()), refused, ", ".join(k for k, v in checks.items() if not v))
    assert all(checks.values()), (checks, rc, prc, stats["server"], text[-800:])


def test_demo_starts_its_plant_with_a_read_only_gcs_link_unless_asked():
    assert "--gcs-read-only" in plant_command(14540, 14580, 18570, True, [])
    assert "--gcs-read-only" not in plant_command(14540, 14580, 18570, True, [], gcs_control=True)
    assert "--gcs-read-only" not in plant_command(14540, 14580, 18570, True, ["--open-gcs-link"])


def test_a_ground_station_that_latches_mid_flight_is_announced_in_both_logs(tmp_path, reliability):
    case = "security/gcs-latch-announced"
    reliability.case(case, family="security", title="a process on a port of its own latches the GCS link while the "
                                                     "vehicle flies",
                     expectation="the plant's log and the app's both name its address and port",
                     figure="logs naming it", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1", "--duration", "4"],
                          lockstep=True)
    stranger = Attacker(flight.plant.gcs_port)
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        from mavlink_bridge import messages as mm
        stranger.send(mm.heartbeat())
        stranger.drain(0.3)
        rc = flight.app.wait()
        prc, stats = flight.close()
    finally:
        stranger.close()
        flight.close()
    port = None
    for m in stranger.of_type("STATUSTEXT"):
        if m.text.startswith("GCS 127.0.0.1:"):
            port = m.text.split(":")[1].split()[0]
    stranger_port = str(port)
    named = {"plant": f"gcs link: partner 127.0.0.1:{stranger_port}" in flight.plant.err.text
                      and "while a flight is in progress" in flight.plant.err.text,
             "app": f"GCS 127.0.0.1:{stranger_port} connected in flight" in flight.app.out.text}
    # down as the plant's own state says: the stranger latched the GCS link, so the harness' listener gets no
    # telemetry any more (docs/security.md, "Plant links")
    ok = all(named.values()) and port is not None and _completed(rc, prc, stats, flight.app.text)
    reliability.run(case, ok, sum(named.values()), ", ".join(k for k, v in named.items() if not v))
    assert ok, (named, rc, prc, flight.plant.err.text[-600:], flight.app.out.text[-600:])
