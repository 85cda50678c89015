"""The plant's output files (issue 17, item 8): `sitl-plant --log` and `--stats` never overwrite an existing file
unless the plant served (then they replace it whole: written beside it, renamed at the end), a bad `--stats` is
refused at the start, and a write error (a full disk) is one line naming the path and a non-zero exit.

Real `sitl-plant` processes; the full disk is a 16 KiB tmpfs, which needs root (`mount -t tmpfs`): without it
those cases skip with the reason.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from reliability_harness import HANG_S, REPO, Lines, _env, free_udp_ports

from offboard.logs.rrd import verify

OLD_LOG, OLD_STATS = b"an earlier recording, worth keeping", b'{"earlier": "statistics"}'


def _plant(*args: str) -> subprocess.Popen:
    port, remote, gcs, gcs_remote = free_udp_ports(4)
    return subprocess.Popen([sys.executable, "-m", "sitl_plant", "--port", str(port), "--remote-port", str(remote),
                             "--gcs-port", str(gcs), "--gcs-remote-port", str(gcs_remote), *args], cwd=REPO,
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _serve_and_stop(*args: str) -> tuple[int, str]:
    """A plant that starts (its banner), serves a moment and is stopped with SIGINT: (exit status, stderr)."""
    proc = _plant(*args)
    err = Lines(proc.stderr)
    started = err.wait(r"^sitl-plant ", timeout=HANG_S) is not None
    if started:
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=HANG_S)
    err.closed(10.0)
    return (rc if started else -1), err.text


def _error_lines(text: str) -> list[str]:
    """Our own lines: rerun's Rust logger adds timestamped ERROR / WARN lines of its own for a failed write."""
    return [line for line in text.splitlines() if line.startswith("sitl-plant: ")]


def _staged(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


def _old_files(folder: Path, reliability, case: str, title: str, expectation: str) -> tuple[Path, Path]:
    """Describe the case (files counted), and an earlier --log and --stats file in `folder`."""
    reliability.case(case, family="files", title=title, expectation=expectation, figure="files", unit="count")
    log, stats = folder / "plant.rrd", folder / "stats.json"
    log.write_bytes(OLD_LOG)
    stats.write_bytes(OLD_STATS)
    return log, stats


def test_a_plant_that_never_served_leaves_existing_files_as_they_were(tmp_path, reliability):
    case = "files/plant-outputs-kept"
    log, stats = _old_files(tmp_path, reliability, case, "sitl-plant --log and --stats onto existing files, its "
                                                         "port in use", "exit 2, one line; both files byte for "
                                                                        "byte as they were, no temporary left")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        res = subprocess.run([sys.executable, "-m", "sitl_plant", "--port", str(busy.getsockname()[1]),
                              "--log", str(log), "--stats", str(stats)], cwd=REPO, env=_env(), capture_output=True,
                             text=True, timeout=HANG_S)
    kept = (log.read_bytes() == OLD_LOG) + (stats.read_bytes() == OLD_STATS)
    lines = [line for line in res.stderr.splitlines() if not line.startswith("compiling")]
    ok = res.returncode == 2 and len(lines) == 1 and "already in use" in lines[0] and kept == 2 \
        and not _staged(tmp_path)
    reliability.run(case, ok, kept, f"exit {res.returncode}: {lines}; left: {_staged(tmp_path)}")
    assert ok, (res.returncode, res.stderr, _staged(tmp_path))


def test_a_plant_that_served_replaces_them_whole(tmp_path, reliability):
    case = "files/plant-outputs-replaced"
    log, stats = _old_files(tmp_path, reliability, case, "sitl-plant --log and --stats onto existing files, "
                                                         "served, SIGINT", "exit 0; the recording verifies, the "
                                                                           "statistics are JSON; no temporary left")
    rc, err = _serve_and_stop("--log", str(log), "--stats", str(stats))
    replaced = (verify(log) is None) + ("links" in json.loads(stats.read_text() or "{}"))
    ok = rc == 0 and replaced == 2 and not _staged(tmp_path)
    reliability.run(case, ok, replaced, f"exit {rc}; left: {_staged(tmp_path)}")
    assert ok, (rc, err, verify(log), _staged(tmp_path))


def test_a_bad_stats_path_is_refused_at_the_start(tmp_path):
    for path, problem in ((tmp_path / "no" / "dir" / "s.json", "does not exist or is not writable"),
                          ("/dev/full", "not a regular file"), (tmp_path, "is a directory")):
        res = subprocess.run([sys.executable, "-m", "sitl_plant", "--stats", str(path)], cwd=REPO, env=_env(),
                             capture_output=True, text=True, timeout=HANG_S)
        assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr      # before any socket or kernel
        assert res.stderr.startswith(f"sitl-plant: error: --stats {path}: ") and problem in res.stderr


@pytest.fixture
def full_disk(tmp_path):
    """A 16 KiB tmpfs: room for a few of the plant's writes, not for a recording."""
    folder = tmp_path / "small"
    folder.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(folder)], capture_output=True,
                         text=True)
    if res.returncode != 0:
        pytest.skip(f"needs root to mount a small tmpfs: {res.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)


@pytest.mark.parametrize("output", ["--log", "--stats"])
def test_a_full_disk_is_one_line_naming_the_path_and_a_non_zero_exit(full_disk, output, reliability):
    case = f"files/plant-full-disk{output}"
    reliability.case(case, family="files", title=f"sitl-plant {output} onto a full file system (16 KiB tmpfs), "
                                                 "served, SIGINT",
                     expectation="a non-zero exit; the last line is ours and names the path", figure="exit status",
                     unit="")
    target = full_disk / ("plant.rrd" if output == "--log" else "stats.json")
    if output == "--stats":
        (full_disk / "filler").write_bytes(os.urandom(16 * 1024 - 1))         # nothing more fits
    rc, err = _serve_and_stop(output, str(target))
    ours = _error_lines(err)
    ok = (rc not in (0, -1) and len(ours) == 1 and err.rstrip().endswith(ours[0])
          and f"{output} {target}" in ours[0] and "Traceback" not in err)
    reliability.run(case, ok, rc, ours[0] if ours else err.strip()[-200:])
    assert ok, (rc, err)
