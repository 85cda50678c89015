"""Issue 17, plant side: the `sitl-plant` process with signals, bad output paths and a closed stdout. Real plant
process, real files; the recording is checked with `rerun rrd verify`.

- SIGTERM and SIGHUP end the plant like Ctrl-C: exit 0, the --log recording finalised (it verifies), --stats written.
- `--log DIR.rrd` (a directory) and a --stats path in a missing directory are one line, exit 2, before any socket.
- --stats replaces its file in one rename: no temporary file is left, and the old file stays until the end.
- `sitl-plant --list-params | head -1` exits 0 without a word on stderr.
- `--exit-when-orphaned SECONDS`: a plant whose client went away while it is disarmed on the ground exits by itself.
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
from reliability_harness import HANG_S, Plant

from mavlink_bridge import messages as mm
from mavlink_bridge.link import Link
from offboard.logs.rrd import verify

REPO = Path(__file__).resolve().parents[1]


def plant_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_plant", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, PYTHONPATH=str(REPO)))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_end_the_plant_like_ctrl_c_with_a_valid_recording(tmp_path, sig, reliability):
    case = f"process/plant-{sig.name.lower()}"
    reliability.case(case, family="process", title=f"{sig.name} to a running sitl-plant --log --stats",
                     expectation="exit 0, the recording verifies, the statistics are written",
                     figure="exit status", unit="code")
    log = tmp_path / "plant.rrd"
    plant = Plant(tmp_path, {}, "--log", str(log)).start()
    plant.proc.send_signal(sig)
    rc = plant.proc.wait(timeout=HANG_S)
    stats = json.loads(plant.stats_path.read_text()) if plant.stats_path.exists() else {}
    problem = verify(log) if log.exists() else "missing"
    ok = rc == 0 and problem is None and "server" in stats
    reliability.run(case, ok, rc, problem or "")
    assert ok, (rc, problem, plant.err.text)


def test_a_directory_as_log_is_one_line_and_exit_2(tmp_path):
    target = tmp_path / "dir.rrd"
    target.mkdir()
    r = plant_cli("--log", str(target))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"sitl-plant: error: --log {target}: is a directory"), r.stderr


@pytest.mark.parametrize("make, problem", [(lambda p: p / "no" / "such" / "stats.json", "does not exist"),
                                           (lambda p: (p / "d").mkdir() or p / "d", "is a directory")])
def test_a_bad_stats_path_is_refused_at_the_start_naming_it(tmp_path, make, problem):
    path = make(tmp_path)
    r = plant_cli("--stats", str(path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"--stats {path}" in r.stderr and problem in r.stderr and "sitl-plant os4" not in r.stderr


def test_stats_replace_their_file_in_one_rename(tmp_path):
    plant = Plant(tmp_path, {})
    plant.stats_path.write_text("old")
    plant.start()
    assert plant.stats_path.read_text() == "old"        # nothing touched while it runs
    rc, stats = plant.stop()
    assert rc == 0 and "server" in stats
    assert sorted(p.name for p in tmp_path.iterdir() if "stats" in p.name) == ["plant-stats.json"]


def test_list_params_into_a_closed_pipe_exits_quietly():
    r = subprocess.run(f"{sys.executable} -m sitl_plant --list-params | head -1; exit ${{PIPESTATUS[0]}}",
                       shell=True, executable="/bin/bash", cwd=REPO, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 0 and r.stderr == "" and r.stdout.count("\n") == 1, (r.returncode, r.stderr)


def _client_comes_and_goes(plant, *, silent_s: float, talk_s: float) -> tuple[bool, bool, int | None, float]:
    """No client for `silent_s`, then a client on the plant's remote port sends HEARTBEATs for `talk_s` and goes:
    (alive while it talked, alive before it came, the plant's exit code, seconds from its going to the exit)."""
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", plant.app_port))          # where the plant's offboard link sends: its client
    link = Link(245, 190)
    try:
        time.sleep(silent_s)
        alive_before = plant.alive
        end = time.monotonic() + talk_s
        while time.monotonic() < end:
            client.sendto(link.encode(mm.heartbeat()), ("127.0.0.1", plant.port))
            time.sleep(0.2)
        alive_while_talking = plant.alive
        gone = time.monotonic()
        rc = plant.proc.wait(timeout=HANG_S)
        after_s = time.monotonic() - gone
    finally:
        client.close()
        if plant.alive:
            plant.kill()
    return alive_while_talking, alive_before, rc, after_s


def test_a_plant_whose_client_is_gone_exits_by_itself_when_asked(tmp_path, reliability):
    case = "process/plant-orphaned"
    reliability.case(case, family="process", title="sitl-plant --exit-when-orphaned 2: the client talks for 3 s, "
                                                   "then goes away; the vehicle is disarmed on the ground",
                     expectation="alive while the client talks; exits 0 by itself about 2 s after it went, "
                                 "statistics written",
                     figure="exit after the client went", unit="s")
    plant = Plant(tmp_path, {}, "--exit-when-orphaned", "2").start()
    alive_while_talking, _, rc, after_s = _client_comes_and_goes(plant, silent_s=0.0, talk_s=3.0)
    stats = json.loads(plant.stats_path.read_text()) if plant.stats_path.exists() else {}
    ok = (alive_while_talking and rc == 0 and 1.5 <= after_s <= HANG_S and "server" in stats
          and "no client for 2 s, disarmed on the ground: exiting" in plant.err.text)
    reliability.run(case, ok, after_s, plant.err.text.strip().splitlines()[-1][:120])
    assert ok, (alive_while_talking, rc, after_s, plant.err.text)


def test_a_plant_waits_for_its_first_client_longer_than_the_orphan_limit(tmp_path, reliability):
    """A cold first run compiles the client's kernels for minutes: a plant no client has talked to yet is not an
    orphan after SECONDS (sitl_plant.server.NO_CLIENT_YET_S), only after its client came and went."""
    case = "process/plant-waits-for-first-client"
    reliability.case(case, family="process", title="sitl-plant --exit-when-orphaned 1: no client for 4 s, then a "
                                                   "client talks for 1 s and goes away",
                     expectation="alive while no client came; exits 0 about 1 s after the client went",
                     figure="exit after the client went", unit="s")
    plant = Plant(tmp_path, {}, "--exit-when-orphaned", "1").start()
    _, alive_before_client, rc, after_s = _client_comes_and_goes(plant, silent_s=4.0, talk_s=1.0)
    ok = alive_before_client and rc == 0 and 0.5 <= after_s <= HANG_S and "no client for 1 s" in plant.err.text
    reliability.run(case, ok, after_s, plant.err.text.strip().splitlines()[-1][:120])
    assert ok, (alive_before_client, rc, after_s, plant.err.text)
