"""Load generators for tests, run as separate processes (`python tests/burners.py ...`), each a bounded loop.

- `flood HOST:PORT[,HOST:PORT...] RATE SECONDS`: junk UDP datagrams from one socket on its own local port to each
  target, RATE per second per target for SECONDS of wall time (paced in 1 ms batches; a busy machine sends fewer),
  then one JSON line on stdout with the datagrams sent per target, the send errors and the wall time the loop took
  (the rate actually reached).
- `spin SECONDS`: burn one CPU (pure Python arithmetic) at nice 0 (where permitted) for at most SECONDS, for
  `pytest --cpu-hog N` (tests/conftest.py); the session stops it earlier.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time

JUNK = os.urandom(60)            # no MAVLink magic byte at the start: parsed as junk if it got through


def flood(targets: list[tuple[str, int]], rate_hz: float, seconds: float) -> dict:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    per_ms = max(1, round(rate_hz / 1000.0))
    sent, errors = [0] * len(targets), 0
    t0 = time.monotonic()
    for ms in range(round(seconds * 1000)):        # bounded: one batch per millisecond of the flood ...
        if time.monotonic() - t0 >= seconds:        # ... and by the wall clock: a busy machine sends fewer
            break
        for i, dest in enumerate(targets):
            for _ in range(per_ms):
                try:
                    sock.sendto(JUNK, dest)
                    sent[i] += 1
                except (BlockingIOError, ConnectionRefusedError, OSError):
                    errors += 1
        delay = t0 + (ms + 1) * 1e-3 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    wall = time.monotonic() - t0
    return {"source_port": sock.getsockname()[1], "sent": sent, "errors": errors, "wall_s": round(wall, 3)}


def spin(seconds: float) -> None:
    try:                                  # nice 0 even under a niced pytest (lowering it needs root)
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except PermissionError:
        pass
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        for i in range(10_000):
            x = (x * 31 + i) % 1_000_003


def main(argv: list[str]) -> int:
    if argv[:1] == ["flood"] and len(argv) == 4:
        targets = [(h, int(p)) for h, p in (t.rsplit(":", 1) for t in argv[1].split(","))]
        print(json.dumps(flood(targets, float(argv[2]), float(argv[3]))), flush=True)
        return 0
    if argv[:1] == ["spin"] and len(argv) == 2:
        spin(float(argv[1]))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
