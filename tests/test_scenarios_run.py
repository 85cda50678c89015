"""`scenarios run` end to end over real MAVLink (the flight process and sitl-plant as subprocesses, loopback UDP):
a short hover passes with complete result files, a failed criterion is named with exit status 1, Ctrl-C stops
every child and leaves the finished scenario's files complete; files are written atomically."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from scenarios.files import write_atomic

REPO = Path(__file__).resolve().parent.parent
HOVER = """
name = "{name}"
description = "a short hover for the tests"
seed = 3
trajectory = "hover:z=1"
duration_s = {duration}

[criteria]
land_and_disarm = true
failsafe = false
diverged = false

[[criteria.error]]
signal = "position"
window_s = [0.5, {duration}]
max = {bound}
"""


def _scenario(tmp_path: Path, name: str, duration: float = 2.0, bound: float = 0.05) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(HOVER.format(name=name, duration=duration, bound=bound))
    return path


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "scenarios.cli", *args]


def _children_of(run_dir: Path) -> list[int]:
    """Processes whose command line names the run folder (the flight process and the plant)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(run_dir).encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


def test_short_scenarios_end_to_end(tmp_path):
    good, bad = _scenario(tmp_path, "hover_ok"), _scenario(tmp_path, "hover_strict", bound=1e-6)
    out = tmp_path / "runs"
    res = subprocess.run(_cli("run", str(good), str(bad), "--out", str(out), "--no-record", "--jobs", "2"),
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    progress = [line for line in res.stdout.splitlines() if "] hover_" in line]
    assert len(progress) == 2 and any("hover_ok: PASS" in line for line in progress)
    assert "FAILED hover_strict: position rms 0.5-2 s" in res.stderr
    result = json.loads((out / "hover_ok" / "result.json").read_text())
    assert result["passed"] and result["failed"] == []
    names = [c["name"] for c in result["criteria"]]
    assert names == ["app outcome", "position rms 0.5-2 s", "diverged", "failsafe triggered", "landed and disarmed"]
    rms = result["criteria"][1]
    assert 0 < rms["measured"] <= 0.05 and rms["bound"] == "<= 0.05 m" and rms["passed"]
    assert result["flight"]["outcome"] == "done" and result["vehicle"]["final"]["landed_and_disarmed"]
    flown = result["flight"]["controller"]              # the gain values flown, not only the file's name
    from offboard.controllers.gains import load_gains
    assert flown["name"] == "amrise" and flown["gains"]["alpha2"] == load_gains("amrise").alpha2
    assert set(result["versions"]) >= {"python", "numpy", "pymavlink", "rerun", "git_commit"}
    assert result["seed"] == 3 and result["scenario_resolved"]["name"] == "hover_ok"
    assert result["plant"]["server"]["lockstep_steps"] > 0          # the plant's statistics file was read
    assert set(result["true_deltas"]) >= {"mass", "inertia", "thrust_coeff"}
    strict = json.loads((out / "hover_strict" / "result.json").read_text())
    assert not strict["passed"] and strict["failed"] == ["position rms 0.5-2 s"]
    assert "| hover_strict | FAIL | position rms 0.5-2 s |" in (out / "summary.md").read_text()
    assert "# hover_ok: PASS" in (out / "hover_ok" / "summary.md").read_text()
    assert not list(out.rglob(".*.tmp")) and not _children_of(out)


@pytest.mark.timing
def test_interrupt_stops_children_and_keeps_finished_results(tmp_path):
    short, long = _scenario(tmp_path, "first"), _scenario(tmp_path, "second", duration=300.0)
    out = tmp_path / "runs"
    # Ctrl-C as a terminal delivers it: SIGINT not ignored in the child, whatever this process inherited (a job
    # started in the background of a non-interactive shell, or under nohup, ignores SIGINT, an exec keeps that,
    # and the CLI then finished the run and exited 0). A handler, unlike SIG_IGN, is not inherited through exec.
    inherited = signal.getsignal(signal.SIGINT)
    if inherited == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen(_cli("run", str(short), str(long), "--out", str(out), "--no-record", "--jobs", "2"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    finally:
        signal.signal(signal.SIGINT, inherited)
    try:
        for line in proc.stdout:                     # wait for the first scenario's progress line
            if "[1/2] first:" in line:
                break
        else:
            pytest.fail(f"no progress line; stderr: {proc.stderr.read()}")
        assert _children_of(out / "second")           # the second flight (started with the first) is under way
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "interrupted" in proc.stderr.read()
    first = json.loads((out / "first" / "result.json").read_text())
    assert first["passed"]
    assert not (out / "second" / "result.json").exists()
    assert "| second | not finished |" in (out / "summary.md").read_text()
    assert not _children_of(out)


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    path = tmp_path / "result.json"
    write_atomic(path, '{"old": true}\n')

    def broken_replace(src, dst):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, '{"new": ')
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_a_run_records_both_sides_by_default(tmp_path):
    """Without --no-record the run folder has one flight.rrd: the app's part and the plant's, merged."""
    from offboard.logs.rrd import timed_rows, verify
    out = tmp_path / "runs"
    res = subprocess.run(_cli("run", str(_scenario(tmp_path, "recorded", duration=1.0)), "--out", str(out)),
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    result = json.loads((out / "recorded" / "result.json").read_text())
    assert "flight.rrd (" in result["recording"] and "plant part complete (merged)" in result["recording"]
    rrd = out / "recorded" / "flight.rrd"
    assert verify(rrd) is None
    rows = timed_rows(rrd)
    assert rows["/plant/position"] > rows["/estimate/position"] > 0      # truth every period, the app per tick
    assert not list((out / "recorded").glob("flight.*.rrd"))              # the parts are gone
