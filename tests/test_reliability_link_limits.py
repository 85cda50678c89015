"""Link limits against a real plant process (issue 17, cases 4 and 7), with pymavlink as the independent client.

- A one-shot pymavlink client (a new process each run: sequence 0, byte for byte the same COMMAND_LONG) run three
  times on each link gets three COMMAND_ACKs, not one (mavlink_bridge.link.DUPLICATE_WINDOW_S).
- One 7,994-byte datagram of 571 PARAM_REQUEST_LIST frames is at most MAX_FRAMES_PER_DATAGRAM (32) requests, and
  the plant's link stats count it as capped.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavlink_bridge.codec import mavlink as C  # noqa: E402
from mavlink_bridge.link import MAX_FRAMES_PER_DATAGRAM, Link  # noqa: E402
from reliability_harness import REPO, Plant  # noqa: E402

M = mavutil.mavlink
RUNS = 3
ONE_SHOT = r"""
import os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
port = int(sys.argv[1])
c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                               dialect="common")
if c.wait_heartbeat(timeout=30) is None:
    sys.exit("no heartbeat")
c.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE,
                        0, 148, 0, 0, 0, 0, 0, 0)
ack = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
print("ACK" if ack is not None and ack.command == 512 else "NO ACK", c.mav.seq)
"""


def _one_shot(port: int) -> str:
    res = subprocess.run([sys.executable, "-c", ONE_SHOT, str(port)], cwd=REPO, capture_output=True, text=True,
                         timeout=90)
    return res.stdout.strip() or res.stderr.strip()[-200:]


def test_a_restarted_one_shot_client_gets_an_ack_every_run(tmp_path, reliability):
    case = "link/restarted-client"
    reliability.case(case, family="link", title=f"a one-shot pymavlink client run {RUNS} times on each link "
                                                "(sequence 0, the same COMMAND_LONG each run)",
                     expectation=f"{RUNS} COMMAND_ACKs per link; the plant counts the restarts, no duplicates",
                     figure="ACKs", unit="count")
    plant = Plant(tmp_path, {}).start()
    try:
        # each client binds the port the plant sends to, as the app and a ground station do: the same address
        results = {name: [_one_shot(port) for _ in range(RUNS)]
                   for name, port in (("offboard", plant.app_port), ("gcs", plant.gcs_remote_port))}
    finally:
        _, stats = plant.stop()
    acks = sum(r.startswith("ACK") for runs in results.values() for r in runs)
    links = {name: stats["links"][name]["link"] for name in results}
    ok = (acks == 2 * RUNS and all(all(r == "ACK 1" for r in runs) for runs in results.values())
          and all(link["restarts"] == RUNS - 1 and link["duplicates"] == 0 for link in links.values()))
    reliability.run(case, ok, acks, f"restarts: offboard {links['offboard']['restarts']}, gcs "
                                    f"{links['gcs']['restarts']}; duplicates {links['offboard']['duplicates']}, "
                                    f"{links['gcs']['duplicates']}")
    assert ok, (results, links)


def test_one_datagram_of_571_param_request_lists_is_capped(tmp_path, reliability):
    case = "link/frames-per-datagram"
    reliability.case(case, family="link", title="one 7,994-byte datagram of 571 PARAM_REQUEST_LIST frames",
                     expectation=f"at most {MAX_FRAMES_PER_DATAGRAM} lists served; the datagram counted as capped",
                     figure="PARAM_VALUEs back", unit="count")
    plant = Plant(tmp_path, {}).start()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{plant.gcs_remote_port}", source_system=255,
                                        source_component=190, dialect="common")
    try:
        assert client.wait_heartbeat(timeout=60) is not None
        tx = Link(255, 190)
        data = b"".join(tx.encode(C.MAVLink_param_request_list_message(1, 1)) for _ in range(571))
        assert len(data) == 7994
        client.port.sendto(data, ("127.0.0.1", plant.gcs_port))
        values, count, quiet_until = 0, 0, time.monotonic() + 10.0
        while time.monotonic() < quiet_until:          # until 2 s pass without a PARAM_VALUE (10 s at first)
            msg = client.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None:
                values, count = values + 1, msg.param_count
                quiet_until = time.monotonic() + 2.0
    finally:
        client.close()
        _, stats = plant.stop()
    link = stats["links"]["gcs"]["link"]
    ok = 0 < values <= MAX_FRAMES_PER_DATAGRAM * count and link["capped"] == 1
    reliability.run(case, ok, values, f"{count} parameters; 571 requests would be {571 * count}; "
                                      f"capped {link['capped']}")
    assert ok, (values, count, link)
