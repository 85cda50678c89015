"""The recording path unwritable or the disk full (issue 9): a clear error at the start, never a crash mid-flight.

- An unwritable directory (a read-only tmpfs) and a file system too small for the flight's recording (a 64 KB
  tmpfs): `offboard --log` refuses at once with one line, exit status 2, before any socket opens.
- A disk that fills up during the flight (a small tmpfs that the test fills once the flight is under way): the flight
  goes on, lands and disarms, and the app says in one line that the recording could not be finished.
The tmpfs mounts need root (CAP_SYS_ADMIN); without it these tests skip with the reason.
"""
from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

import pytest

from reliability_harness import FAST_LAND, HANG_S, App, start_flight


@contextlib.contextmanager
def tmpfs(path: Path, options: str):
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs ({res.stderr.strip() or 'mount failed'}): needs root")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.mark.parametrize("options, problem", [("ro,size=64k", "not writable"), ("size=64k", "MB free")])
def test_an_unusable_recording_path_is_refused_at_the_start(tmp_path, options, problem, reliability):
    case = f"recording/{'read-only' if options.startswith('ro') else 'too-small'}"
    reliability.case(case, family="recording", title=f"--log on a {'read-only' if 'ro' in options else '64 KB'} "
                                                     f"tmpfs",
                     expectation="one line at the start, exit 2, no socket opened", figure="runs", unit="count")
    with tmpfs(tmp_path / "mnt", options) as mnt:
        app = App(0, "--log", str(mnt / "flight.rrd"), "--connect-timeout", "1").start()
        rc = app.wait(timeout=HANG_S)
    err = app.err.text
    ok = rc == 2 and err.count("\n") == 1 and err.startswith("offboard: error: --log") and problem in err \
        and "vehicle" not in app.out.text
    reliability.run(case, ok, 1, err.strip()[:150])
    assert ok, app.text


def test_a_disk_that_fills_up_mid_flight_does_not_stop_the_flight(tmp_path, reliability):
    case = "recording/full-mid-flight"
    reliability.case(case, family="recording", title="the recording's file system fills up during the flight",
                     expectation="the flight completes, lands and disarms; one line says the recording is not "
                                 "finished", figure="runs", unit="count")
    with tmpfs(tmp_path / "mnt", "size=96m") as mnt:      # room for the start check (about 60 MB)
        flight = start_flight(tmp_path / "run", {"params": FAST_LAND},
                              ["--trajectory", "hover:z=1", "--duration", "20", "--log", str(mnt / "flight.rrd")],
                              lockstep=True)
        try:
            assert flight.app.out.wait(r"\] track: "), flight.app.text
            with open(mnt / "filler", "wb") as f, contextlib.suppress(OSError):   # ENOSPC ends the filling
                while True:
                    f.write(b"\0" * (1 << 20))
            rc = flight.app.wait(timeout=HANG_S)
            down = flight.gcs.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
        finally:
            flight.close()
    out = flight.app.out.text
    ok = rc == 0 and down and "flight complete" in out and "recording not finished" in out \
        and "Traceback" not in flight.app.text
    line = next((line for line in out.splitlines() if "recording" in line), "")
    reliability.run(case, ok, 1, f"exit {rc}; {line.strip()[:150]}")
    assert ok, flight.app.text
