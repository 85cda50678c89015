"""The `offboard` command line outside a flight: `simulate --log`, `scenario`, and their one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from offboard.logs.rrd import timed_rows, verify

REPO = Path(__file__).resolve().parents[1]


def offboard(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_simulate_log_writes_a_recording_with_the_controller_signals(tmp_path):
    path = tmp_path / "sim.rrd"
    r = offboard("simulate", "--duration", "1", "--uncertainty", "0.1", "--seed", "2", "--log", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines()[-1].endswith(f": {path} (vehicle 0)")
    assert verify(path) is None
    rows = timed_rows(path)
    steps = rows["/plant/position"]
    assert steps == 1 + round(1.0 / 2e-3)                        # every control step, t = 0 included
    assert rows["/controller/lambda_hat_1"] == rows["/command/thrust"] == steps


def test_simulate_refuses_a_bad_log_name_before_running(tmp_path):
    r = offboard("simulate", "--duration", "30", "--log", str(tmp_path / "sim.txt"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == f"offboard: error: --log {tmp_path / 'sim.txt'}: expected a file name ending in .rrd\n"


def test_scenario_is_scenarios_run():
    r = offboard("scenario", "no_such_scenario")
    assert r.returncode == 2 and r.stderr.startswith("scenarios: error: no_such_scenario: no such file or shipped "
                                                     "scenario (shipped: ")
    assert "scenario" in offboard("--help").stdout


def test_simulate_refuses_an_absurd_duration_in_one_line():
    r = offboard("simulate", "--duration", "1e12")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == "offboard: error: duration_s: at most 3600 s, got 1000000000000.0\n"
