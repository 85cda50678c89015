"""An unprivileged man in the middle (issue 28, case 1), run as its own process by the security tests.

It binds two ephemeral loopback ports of its own (no root: it cannot spoof an address or sniff), then:
- sends one unsigned HEARTBEAT to the plant's offboard port, so a plant that latches its first sender (PX4's rule)
  takes the relay for its client;
- sends an unsigned autopilot HEARTBEAT (sysid 1, compid 1) to the app's port every 0.2 s until the app talks to
  it, so an app that latches the first whole frame takes the relay for its vehicle;
- relays every datagram both ways, each held back `--delay` seconds (0.4 s tilted the vehicle past 60 deg).
Signed frames it relays unchanged: it has no key. `--status FILE` gets its counters as JSON, rewritten every
0.2 s and at SIGTERM / SIGINT: what reached it from each side and what it forwarded.

    python tests/mitm_relay.py --plant PORT --app PORT [--delay S] --status FILE
"""
from __future__ import annotations

import argparse
import heapq
import json
import os
import selectors
import signal
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_bridge import messages as mm  # noqa: E402
from mavlink_bridge import px4  # noqa: E402
from mavlink_bridge.link import Link  # noqa: E402

HELLO_PERIOD_S = 0.2


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--plant", type=int, required=True, help="the plant's offboard port")
    p.add_argument("--app", type=int, required=True, help="the app's port")
    p.add_argument("--delay", type=float, default=0.0, help="hold every datagram back this long [s]")
    p.add_argument("--status", type=Path, required=True)
    args = p.parse_args()
    plant, app = ("127.0.0.1", args.plant), ("127.0.0.1", args.app)
    faces_plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    faces_app = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (faces_plant, faces_app):
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    counts = {"from_plant": 0, "from_app": 0, "to_plant": 0, "to_app": 0, "hellos": 0,
              "ports": [faces_plant.getsockname()[1], faces_app.getsockname()[1]]}

    def save(*_):
        tmp = args.status.with_suffix(".tmp")
        tmp.write_text(json.dumps(counts))
        os.replace(tmp, args.status)

    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    gcs, vehicle = Link(255, 190), Link(1, 1)
    faces_plant.sendto(gcs.encode(mm.heartbeat()), plant)       # a ground station's, as the app sends
    sel = selectors.DefaultSelector()
    sel.register(faces_plant, selectors.EVENT_READ, "from_plant")
    sel.register(faces_app, selectors.EVENT_READ, "from_app")
    queue: list[tuple[float, int, socket.socket, bytes, tuple, str]] = []
    seq = 0
    next_hello = next_save = time.monotonic()
    while not stop:
        now = time.monotonic()
        if counts["from_app"] == 0 and now >= next_hello:
            try:
                faces_app.sendto(vehicle.encode(px4.heartbeat(px4.Px4Mode.AUTO_LOITER, False)), app)
                counts["hellos"] += 1
            except OSError:
                pass
            next_hello = now + HELLO_PERIOD_S
        if now >= next_save:
            save()
            next_save = now + 0.2
        while queue and queue[0][0] <= now:
            _, _, sock, data, dest, what = heapq.heappop(queue)
            try:
                sock.sendto(data, dest)
                counts[what] += 1
            except OSError:
                pass
        timeout = min([0.02] + [max(0.0, queue[0][0] - now)] if queue else [0.02])
        for key, _ in sel.select(timeout):
            sock = key.fileobj
            while True:
                try:
                    data = sock.recv(65536)
                except (BlockingIOError, ConnectionRefusedError):
                    break
                counts[key.data] += 1
                out, dest, what = (faces_app, app, "to_app") if key.data == "from_plant" else \
                    (faces_plant, plant, "to_plant")
                seq += 1
                heapq.heappush(queue, (time.monotonic() + args.delay, seq, out, data, dest, what))
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
