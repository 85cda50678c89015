"""Issue 28 case 1: an ordinary local process (no root) between the app and the plant, signed and unsigned.

The relay (tests/mitm_relay.py, its own process) starts before the app: one HEARTBEAT to the plant's offboard
port, unsigned autopilot HEARTBEATs to the app's port, then it relays both ways, each datagram held back 0.4 s
(what tilted the vehicle past 60 deg and landed it at 5.8 m/s in the issue). Real plant and app processes, real
UDP on loopback.

- Pinned peers (the default of both processes, docs/security.md "Plant links"): each socket is connected to the
  configured peer from the start, so the kernel drops the relay's datagrams; neither process ever sends it one
  and the flight completes, signed or not. Both logs name the partner's address and port.
- PX4's first-sender rule asked for (`sitl-plant --latch-first`, `offboard --peer any`), signed: the relay takes
  both links, but every frame it delivers is older than the freshness window (mavlink_bridge.signing rule 5), so
  neither process takes anything from it; the app never hears the vehicle, says so with the refusals counted and
  both addresses, and the vehicle never leaves the ground.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mavlink_bridge import write_key
from reliability_harness import FAST_LAND, HANG_S, App, GroundStation, Plant, _env

REPO = Path(__file__).resolve().parents[1]
RELAY = Path(__file__).resolve().parent / "mitm_relay.py"
HOLD_S = 0.4
KEY = bytes(range(32))


class Relay:
    def __init__(self, workdir: Path, plant_port: int, app_port: int, delay_s: float) -> None:
        self.status_path = workdir / "relay.json"
        self.proc = subprocess.Popen([sys.executable, str(RELAY), "--plant", str(plant_port), "--app", str(app_port),
                                      "--delay", repr(delay_s), "--status", str(self.status_path)], cwd=REPO,
                                     env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + HANG_S
        while not self.status_path.exists() or self.status()["hellos"] == 0:
            assert self.proc.poll() is None and time.monotonic() < deadline, self.proc.stderr.read()
            time.sleep(0.05)

    def status(self) -> dict:
        return json.loads(self.status_path.read_text())

    def stop(self) -> dict:
        self.proc.terminate()
        self.proc.wait(timeout=HANG_S)
        return self.status()


def _mitm(tmp_path: Path, *, signed: bool, pinned: bool, lockstep: bool, app_args: list[str]):
    """Ground station, plant, relay (before the app), app; everything stopped: (app, gcs, plant stderr, plant
    stats, relay counters, app exit status, plant exit status)."""
    config = {"params": FAST_LAND, "lockstep": {"enabled": lockstep}}
    args = []
    if signed:
        key = tmp_path / "key.hex"
        write_key(key, KEY)
        config["mavlink"] = {"signing_key": str(key)}
        app_args = [*app_args, "--signing-key", str(key)]
    if not pinned:
        args.append("--latch-first")
    gcs = GroundStation()
    plant = Plant(tmp_path, config, *args, gcs_remote_port=gcs.port).start()
    relay = app = None
    try:
        relay = Relay(tmp_path, plant.port, plant.app_port, HOLD_S)
        time.sleep(0.5)                     # the relay's HEARTBEAT has reached the plant, its hellos the app's port
        app = App(plant.app_port, *(["--lockstep"] if lockstep else []), *app_args,
                  peer=plant.port if pinned else "any").start()
        rc = app.wait(timeout=HANG_S * 2)
        gcs.wait(lambda s: not s.armed and s.heartbeats > 0, timeout=HANG_S)
        counts = relay.stop()
        prc, stats = plant.stop()
        return app, gcs, plant.err.text, stats, counts, rc, prc
    finally:
        if app is not None and app.proc.poll() is None:
            app.kill()
        if relay is not None and relay.proc.poll() is None:
            relay.proc.kill()
        if plant.alive:
            plant.stop()
        gcs.close()


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_relay_started_before_the_app_gets_nothing_from_pinned_peers(tmp_path, reliability, signed):
    case = f"security/mitm-relay-pinned-{'signed' if signed else 'unsigned'}"
    reliability.case(case, family="security",
                     title=f"an unprivileged relay started before the app, {'signed' if signed else 'unsigned'} "
                           f"link: latching HEARTBEATs to both ports, then relaying both ways 0.4 s late",
                     expectation="the relay gets nothing from either process; the flight completes; both logs name "
                                 "the partner's address and port",
                     figure="datagrams that reached the relay", unit="count")
    app, gcs, plant_err, stats, counts, rc, prc = _mitm(tmp_path, signed=signed, pinned=True, lockstep=True,
                                                        app_args=["--trajectory", "hover:z=1", "--duration", "3"])
    reached = counts["from_plant"] + counts["from_app"]
    out = app.out.text
    m_app = [line for line in out.splitlines() if "vehicle 1/1 on" in line]
    checks = {
        "the relay got nothing": reached == 0 and counts["to_plant"] == counts["to_app"] == 0,
        "the flight completes": rc == 0 and prc == 0 and "flight complete: landed and disarmed" in out,
        "down and disarmed": gcs.state.ever_armed and not gcs.state.armed,
        "the app names its partner": bool(m_app) and "(pinned)" in m_app[0],
        "the plant names its partner": "offboard link: partner 127.0.0.1:" in plant_err
                                       and "(pinned)" in plant_err,
    }
    reliability.run(case, all(checks.values()), reached, ", ".join(k for k, v in checks.items() if not v))
    assert all(checks.values()), (checks, counts, out[-1500:], plant_err[-1500:])


def test_a_relay_that_holds_signed_frames_back_is_refused_when_latching_is_asked_for(tmp_path, reliability):
    case = "security/mitm-relay-latching-signed"
    reliability.case(case, family="security",
                     title="PX4's first-sender rule asked for on both sides (--latch-first, --peer any), signed, "
                           "real time: a relay started first holds every frame back 0.4 s",
                     expectation="every relayed frame refused as late on both sides; the app never hears the "
                                 "vehicle and says so with both addresses; the vehicle never arms",
                     figure="frames refused as late (plant + app)", unit="count")
    app, gcs, plant_err, stats, counts, rc, prc = _mitm(tmp_path, signed=True, pinned=False, lockstep=False,
                                                        app_args=["--trajectory", "hover:z=1", "--duration", "3",
                                                                  "--connect-timeout", "5"])
    relay_plant, relay_app = counts["ports"]
    plant_late = stats["links"]["offboard"]["link"]["late"]
    err = app.err.text
    app_late = int(err.split(" late")[0].rsplit(" ", 1)[-1]) if " late" in err else 0
    checks = {
        "the relay carried frames": counts["to_app"] > 0,
        # the app's own HEARTBEATs, relayed late (the relay's single unsigned HEARTBEAT is allow-listed)
        "the plant took nothing relayed": plant_late >= counts["to_plant"] - 1,
        "the app never heard the vehicle": rc == 3 and "no vehicle" in err and app_late > 0,
        "the app names the relay": f"127.0.0.1:{relay_app}" in err,
        "the plant names the relay": f"offboard link: partner 127.0.0.1:{relay_plant}" in plant_err,
        "the vehicle never armed": not gcs.state.ever_armed and prc == 0,
    }
    reliability.run(case, all(checks.values()), plant_late + app_late, ", ".join(k for k, v in checks.items() if not v))
    assert all(checks.values()), (checks, counts, err[-1500:], plant_err[-1500:], stats["links"]["offboard"])
