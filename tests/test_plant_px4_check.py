"""The shared independent client ../shared/checks/px4_offboard_check.py (outside the repo; CI keeps a copy of
shared/ beside the checkout) against the default plant (os4, hover output 0.75): heartbeat, offboard-rules, fuzz
and signing, each against its own plant process, run at the same time."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from plant_harness import REPO, PlantProcess

CHECK = REPO.parent / "shared" / "checks" / "px4_offboard_check.py"
pytestmark = pytest.mark.skipif(not CHECK.is_file(), reason=f"{CHECK} not found (shared/ is not beside the repo)")


def test_px4_offboard_check(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text(os.urandom(32).hex() + "\n")
    key_file.chmod(0o600)
    runs = {"heartbeat": ([], []), "offboard-rules": ([], []), "fuzz": ([], []),
            "signing": (["--signing-key", str(key_file)], [str(key_file)])}
    plants, checks = {}, {}
    try:
        for name, (plant_args, check_args) in runs.items():
            plants[name] = PlantProcess(tmp_path, *plant_args).__enter__()
            env = dict(os.environ, PORT=str(plants[name].remote_port))
            checks[name] = subprocess.Popen([sys.executable, str(CHECK), name, *check_args], cwd=tmp_path, env=env,
                                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        results = {name: (p.wait(timeout=90), p.stdout.read().strip()) for name, p in checks.items()}
    finally:
        for plant in plants.values():
            plant.__exit__(None, None, None)
    failed = {name: out for name, (rc, out) in results.items() if rc != 0}
    assert not failed, failed
    for plant in plants.values():
        assert plant.result[0] == 0
