"""Writers that replace only what is theirs (issue 28 item 10): run as root (as in most containers), a write through
a temporary file and a rename used to replace whatever the path named: `scenarios sweep --png /dev/full` turned
the device node into a PNG. Every writer of ours goes through mavlink_bridge.files (check_output before the run,
write_replacing / replace_checked at the end): an absent path or a regular file is written, a device node, a
directory, a FIFO or a symbolic link is refused with one line, and left as it was.

The device nodes are made here, in the test's folder (os.mknod, root only: 1,7 is /dev/full's number, 1,3
/dev/null's); no real device node is written to.
"""
from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from mavlink_bridge.files import OutputFileError, check_output, replace_checked, write_replacing
from offboard.logs.rrd import merge_parts
from offboard.logs.ulog.writer import ULogWriter
from scenarios.files import write_atomic
from sitl_plant.vehicle.recording import RecordingError

REPO = Path(__file__).resolve().parents[1]
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="os.mknod of a device node needs root")


def _targets(d: Path) -> dict[str, Path]:
    """One of each thing a writer must not replace, in `d`: two device nodes, a directory, a FIFO, a symlink to a
    file of the user's elsewhere, and a dangling symlink."""
    out = {"full": d / "full.png", "null": d / "null.png", "dir": d / "dir.png", "fifo": d / "fifo.png",
           "link": d / "link.png", "dangling": d / "dangling.png"}
    os.mknod(out["full"], 0o600 | stat.S_IFCHR, os.makedev(1, 7))
    os.mknod(out["null"], 0o600 | stat.S_IFCHR, os.makedev(1, 3))
    out["dir"].mkdir()
    os.mkfifo(out["fifo"])
    (d / "elsewhere").mkdir()
    (d / "elsewhere" / "mine.png").write_bytes(b"the user's file")
    out["link"].symlink_to(d / "elsewhere" / "mine.png")
    out["dangling"].symlink_to(d / "elsewhere" / "absent.png")
    return out


def _unchanged(d: Path, targets: dict[str, Path]) -> None:
    assert stat.S_ISCHR(os.lstat(targets["full"]).st_mode) and stat.S_ISCHR(os.lstat(targets["null"]).st_mode)
    assert targets["dir"].is_dir() and stat.S_ISFIFO(os.lstat(targets["fifo"]).st_mode)
    assert targets["link"].is_symlink() and targets["dangling"].is_symlink()
    assert (d / "elsewhere" / "mine.png").read_bytes() == b"the user's file"
    assert not (d / "elsewhere" / "absent.png").exists()
    assert not [p for p in d.iterdir() if p.name.startswith(".")], list(d.iterdir())    # no temporary left


@root_only
def test_the_helper_refuses_each_kind_and_writes_regular_files(tmp_path):
    targets = _targets(tmp_path)
    for name, path in targets.items():
        with pytest.raises(OutputFileError) as info:
            write_replacing(path, b"png", "--png")
        assert str(info.value).startswith(f"--png {path}: ") and "\n" not in str(info.value), name
    _unchanged(tmp_path, targets)
    ok = tmp_path / "ok.png"
    write_replacing(ok, b"first")
    write_replacing(ok, b"second")
    assert ok.read_bytes() == b"second"
    with pytest.raises(OutputFileError, match="does not exist or is not writable"):
        check_output(tmp_path / "absent" / "x.png", "--png")
    assert check_output(tmp_path / "absent" / "x.png", "--png", parents=True)
    with pytest.raises(OutputFileError, match="exists"):
        check_output(ok, overwrite=False)


@root_only
def test_a_device_swapped_in_after_the_check_is_not_renamed_over(tmp_path):
    """The rename checks again: a path that became a device node during the run is refused at the end."""
    out = tmp_path / "result.json"
    check_output(out, "--out")
    os.mknod(out, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
    tmp = tmp_path / ".result.json.tmp"
    tmp.write_text("{}")
    with pytest.raises(OutputFileError):
        replace_checked(tmp, out, "--out")
    assert stat.S_ISCHR(os.lstat(out).st_mode)


@root_only
def test_the_library_writers_refuse_them(tmp_path):
    """scenarios.files.write_atomic (every result, CSV, Markdown and PNG of the batch commands, tune's gain file),
    the ULog writer (--ulog, export-ulog) and the .rrd merge (--log)."""
    targets = _targets(tmp_path)
    for path in targets.values():
        with pytest.raises(OutputFileError):
            write_atomic(path, "x")
        with pytest.raises(OutputFileError):
            ULogWriter(0).write(path)
        with pytest.raises(RecordingError):
            merge_parts([tmp_path / "absent.rrd"], path)
    _unchanged(tmp_path, targets)


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *cmd], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))


@root_only
@pytest.mark.parametrize("kind", ["full", "null", "dir", "fifo", "link", "dangling"])
def test_the_commands_refuse_them_before_anything_runs(tmp_path, kind):
    targets = _targets(tmp_path)
    path = targets[kind]
    rrd = path.with_name(path.stem + ".rrd")
    if kind in ("full", "null"):
        os.mknod(rrd, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
    elif kind == "dir":
        rrd.mkdir()
    elif kind == "fifo":
        os.mkfifo(rrd)
    else:
        rrd.symlink_to(tmp_path / "elsewhere" / ("mine.png" if kind == "link" else "absent.rrd"))
    commands = {
        "scenarios sweep --png": (["scenarios.cli", "sweep", "--seeds", "1", "--duration", "1", "--controllers",
                                   "mrise", "--levels", "0", "--disturbance", "off", "--jobs", "1", "--out",
                                   str(tmp_path / "sweep"), "--png", str(path)], str(path)),
        "scenarios tune --out": (["scenarios.cli", "tune", "se3", "--budget", "1", "--jobs", "1", "--out", str(path)],
                                 str(path)),
        "sitl-plant --stats": (["sitl_plant", "--stats", str(path)], str(path)),
        "offboard --log": (["offboard.cli", "--udp", "0", "--log", str(rrd), "--connect-timeout", "1"], str(rrd)),
        "offboard import-ulog -o": (["offboard.cli", "import-ulog", str(REPO / "tests/data/px4-ulog/"
                                                                    "sample_log_small.ulg"), "-o", str(rrd)], str(rrd)),
    }
    for what, (cmd, named) in commands.items():
        res = _run(*cmd)
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert res.returncode == 2, (what, res.returncode, res.stdout[-500:], res.stderr[-500:])
        assert len(lines) == 1 and named in lines[0] and "Traceback" not in res.stderr, (what, res.stderr)
    _unchanged(tmp_path, targets)
