"""Hostile and foreign PX4 logs (issue 28 item 6, issue 27 item 4): `offboard import-ulog` and the ULog reader.

Logs made by altering the two real ones in tests/data/px4-ulog (tests/ulog_surgery.py): a field or a topic that
another PX4 release lacks, a truncated file; and hostile ones: a 2 GB sparse file behind a ULog header, a format
that refers to itself. Each through the real command in its own process: one line, exit 2 for what cannot be
imported, no traceback, no partial .rrd; bounded memory (the child's peak RSS, from getrusage).
"""
from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

import ulog_surgery as surgery
from offboard.logs.ulog.reading import UlogError, check_framing

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data" / "px4-ulog"
SMALL, EVENTS = DATA / "sample_log_small.ulg", DATA / "sample_px4_events.ulg"
HEADER = b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0)
PEAK_RSS_LIMIT_MB = 600          # the interpreter with rerun, numpy and pyulog imported is about 250 MB


# The child's peak RSS is measured by a small intermediate process: Linux carries a forked process's high-water
# RSS across exec, so a child forked from the test process (hundreds of MB deep into the suite: 773 MB was read
# in CI) would report the test process's size, not its own.
_MEASURED = ("import os, subprocess, sys\n"
             "child = subprocess.Popen(sys.argv[1:])\n"
             "_, status, usage = os.wait4(child.pid, 0)\n"
             "sys.stderr.write(f'peak-rss-kb {usage.ru_maxrss}\\n')\n"
             "sys.exit(os.waitstatus_to_exitcode(status))\n")


def _import(ulg: Path, out: Path) -> tuple[int, str, str, float]:
    """offboard import-ulog ulg -o out in a child: (exit status, stdout, stderr, that child's peak RSS [MB])."""
    proc = subprocess.run([sys.executable, "-c", _MEASURED, sys.executable, "-m", "offboard.cli", "import-ulog",
                           str(ulg), "-o", str(out)], capture_output=True, text=True, timeout=600, cwd=REPO,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    err, _, marker = proc.stderr.rstrip("\n").rpartition("\n")
    if not marker.startswith("peak-rss-kb "):             # the child wrote nothing: the marker is all there is
        err, marker = "", proc.stderr.strip()
    return proc.returncode, proc.stdout, err + "\n" if err else "", int(marker.split()[1]) / 1024


def _refused(rc: int, out: str, err: str, rrd: Path, *words: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert all(w in lines[0] for w in words), lines
    assert not rrd.exists() and not list(rrd.parent.glob(f".{rrd.name}*")), list(rrd.parent.iterdir())


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _self_referential_format() -> bytes:
    """A ULog header, flag bits, a format whose field has its own type ('a:a x;'), a subscription to it and one
    data message: pyulog resolves the field's type by recursion, without end (issue 28: RecursionError)."""
    return (HEADER + _message("B", bytes(40)) + _message("F", b"a:a x;")
            + _message("A", bytes([0]) + struct.pack("<H", 0) + b"a") + _message("D", struct.pack("<H", 0) + bytes(8)))


def test_a_format_that_refers_to_itself_is_one_line(tmp_path):
    ulg = tmp_path / "loop.ulg"
    ulg.write_bytes(_self_referential_format())
    assert len(ulg.read_bytes()) < 100
    rc, out, err, _ = _import(ulg, tmp_path / "loop.rrd")
    _refused(rc, out, err, tmp_path / "loop.rrd", str(ulg), "refers to itself")


def test_a_2_gb_sparse_file_behind_a_ulog_header_is_refused_at_once_in_bounded_memory(tmp_path):
    ulg = tmp_path / "zeros.ulg"
    with open(ulg, "wb") as f:
        f.write(HEADER)
        f.truncate(2 * 2**30)                 # sparse: nothing but the header is on disk
    rc, out, err, peak_mb = _import(ulg, tmp_path / "zeros.rrd")
    _refused(rc, out, err, tmp_path / "zeros.rrd", str(ulg), "damaged")
    assert peak_mb < PEAK_RSS_LIMIT_MB, peak_mb


def test_a_file_over_the_size_limit_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from offboard.logs.ulog import reading
    ulg = tmp_path / "big.ulg"
    ulg.write_bytes(SMALL.read_bytes())
    monkeypatch.setattr(reading, "MAX_ULOG_BYTES", 1000)
    with pytest.raises(UlogError, match="larger than"):
        check_framing(ulg)


@pytest.mark.parametrize("fraction", [0.5, 0.999])
def test_a_truncated_real_log_is_one_line_and_leaves_no_file(tmp_path, fraction):
    ulg = tmp_path / "cut.ulg"
    surgery.truncated(EVENTS, ulg, fraction)
    rc, out, err, _ = _import(ulg, tmp_path / "cut.rrd")
    _refused(rc, out, err, tmp_path / "cut.rrd", str(ulg), "truncated")


@pytest.mark.parametrize("src, topic, field", [
    (SMALL, "vehicle_local_position", "ax"),
    (EVENTS, "vehicle_local_position", "vz"),
    (SMALL, "vehicle_angular_velocity", "xyz"),        # an array field (float[3] xyz): all of it
    (SMALL, "vehicle_attitude_setpoint", "q_d"),
    (SMALL, "vehicle_status", "nav_state"),
])
def test_a_log_whose_release_lacks_a_field_imports_and_names_it(tmp_path, src, topic, field):
    ulg = tmp_path / "older.ulg"
    surgery.without_field(src, ulg, topic, field)
    rrd = tmp_path / "older.rrd"
    rc, out, err, _ = _import(ulg, rrd)
    assert rc == 0 and "Traceback" not in err, (rc, out, err)
    assert rrd.is_file() and not list(tmp_path.glob(".older.rrd*"))
    assert f"{topic}.{field}" in out.split("skipped, not in this release:")[-1], out


@pytest.mark.parametrize("topic", ["vehicle_attitude", "vehicle_status", "vehicle_local_position_setpoint"])
def test_a_log_without_a_topic_imports_and_names_it(tmp_path, topic):
    ulg = tmp_path / "less.ulg"
    surgery.without_topic(SMALL, ulg, topic)
    rrd = tmp_path / "less.rrd"
    rc, out, err, _ = _import(ulg, rrd)
    assert rc == 0 and "Traceback" not in err, (rc, out, err)
    assert topic in out.split("not in the log:")[-1], out


def test_a_log_without_the_required_topic_is_one_line(tmp_path):
    ulg = tmp_path / "nolp.ulg"
    surgery.without_topic(SMALL, ulg, "vehicle_local_position")
    rc, out, err, _ = _import(ulg, tmp_path / "nolp.rrd")
    _refused(rc, out, err, tmp_path / "nolp.rrd", "vehicle_local_position")


@pytest.mark.skipif(os.geteuid() != 0, reason="os.mknod of a character device needs root")
def test_the_import_replaces_no_device_node_or_symlink(tmp_path):
    """Run as root here: the output path is checked before the import and before the final rename."""
    import stat
    node = tmp_path / "full"
    os.mknod(node, 0o600 | stat.S_IFCHR, os.makedev(1, 7))     # a /dev/full of our own, in the tmp dir
    link = tmp_path / "link.rrd"
    target = tmp_path / "elsewhere.rrd"
    target.write_bytes(b"the user's")
    link.symlink_to(target)
    for out in (node, link):
        rc, _, err, _ = _import(SMALL, out)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and str(out) in err, (rc, err)
    assert stat.S_ISCHR(os.lstat(node).st_mode) and link.is_symlink() and target.read_bytes() == b"the user's"
