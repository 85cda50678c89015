"""Files that are not data files (issue 17, case 8), through the real command lines.

Every file the project reads goes through mavlink_bridge.files.read_input: a FIFO (with no writer: reading it would
block forever), /dev/zero (reading it would take all memory), a directory, a file larger than the limit, and a TOML
file of 100,000 nested `[` (a RecursionError traceback before), each given to every flag that names a file. Each
must end with one line naming the path, exit 2, within the timeout (the timeout bounds a hang; it is not a speed
assertion). The unit checks below drive read_input directly with the same files.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mavlink_bridge.files import InputFileError, read_input
from mavlink_bridge.signing import MAX_KEY_FILE_BYTES
from sitl_plant.vehicle.tomlfile import MAX_TOML_BYTES

REPO = Path(__file__).resolve().parents[1]
HANG_S = 60.0


@pytest.fixture
def bad_files(tmp_path) -> dict[str, Path]:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    huge = tmp_path / "huge.toml"
    with open(huge, "wb") as f:
        f.truncate(MAX_TOML_BYTES + 1)           # sparse: 1 MiB of NUL bytes and one more
    nested = tmp_path / "nested.toml"
    nested.write_text("a = " + "[" * 100_000 + "\n")
    directory = tmp_path / "dir.toml"
    directory.mkdir()
    return {"fifo": fifo, "/dev/zero": Path("/dev/zero"), "directory": directory, "huge": huge, "nested": nested}


EXPECTED = {"fifo": "is a FIFO, not a regular file", "/dev/zero": "is a character device, not a regular file",
            "directory": "is a directory, not a regular file", "huge": "larger than 1,048,576 bytes",
            "nested": "nested too deeply"}

# (program, arguments before the file, the flag or form that names it, after); {} is the file
COMMANDS = [
    ("sitl_plant", ["--vehicle", "{}"]),
    ("sitl_plant", ["--config", "{}"]),
    ("sitl_plant", ["--signing-key", "{}"]),
    ("offboard.cli", ["simulate", "--gains", "{}"]),
    ("offboard.cli", ["simulate", "--vehicle", "{}"]),
    ("offboard.cli", ["simulate", "--trajectory", "minsnap:{}"]),
    ("offboard.cli", ["--udp", "0", "--signing-key", "{}"]),
    ("scenarios.cli", ["check", "{}"]),
    ("scenarios.cli", ["run", "{}"]),
]


def _run(module: str, args: list[str], path: Path) -> subprocess.CompletedProcess:
    argv = [a.replace("{}", str(path)) for a in args]
    return subprocess.run([sys.executable, "-m", module, *argv], cwd=REPO, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=HANG_S, stdin=subprocess.DEVNULL)


def test_every_file_flag_refuses_fifos_devices_directories_huge_and_nested_files(bad_files, reliability):
    case = "loaders/not-a-data-file"
    reliability.case(case, family="loaders", title="a FIFO, /dev/zero, a directory, a file over the limit and "
                                                   "100,000 nested [ to every flag that names a file",
                     expectation="one line naming the path and what it is, exit 2, no hang, no traceback",
                     figure="command lines", unit="count")
    failures = []
    tried = 0
    for module, args in COMMANDS:
        for kind, path in bad_files.items():
            if "--signing-key" in args and kind == "nested":
                continue                          # a key file is not TOML: its too-large case is below
            tried += 1
            res = _run(module, args, path)
            expected = EXPECTED[kind] if "--signing-key" not in args or kind != "huge" else "larger than 4,096"
            one_line = res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
            if not (res.returncode == 2 and one_line and str(path) in res.stderr and expected in res.stderr):
                failures.append((module, args, kind, res.returncode, res.stderr[-300:]))
    reliability.run(case, not failures, tried, f"{len(failures)} wrong" if failures else "")
    assert not failures, failures


def test_read_input_unit(bad_files, tmp_path):
    for kind in ("fifo", "/dev/zero", "directory", "huge"):
        with pytest.raises(InputFileError, match=EXPECTED[kind]):
            read_input(bad_files[kind], MAX_TOML_BYTES)
    with pytest.raises(InputFileError, match="cannot read signing key: No such file"):
        read_input(tmp_path / "missing", 10, "signing key")
    exact = tmp_path / "exact"
    exact.write_bytes(b"x" * MAX_KEY_FILE_BYTES)
    assert read_input(exact, MAX_KEY_FILE_BYTES) == b"x" * MAX_KEY_FILE_BYTES
    with pytest.raises(InputFileError, match="larger than 4,095 bytes"):
        read_input(exact, MAX_KEY_FILE_BYTES - 1)
    link = tmp_path / "link-to-zero"
    link.symlink_to("/dev/zero")                 # a symlink is followed: what it points at decides
    with pytest.raises(InputFileError, match="character device"):
        read_input(link, 100)
