"""A cold numba cache is said, and a cold two-terminal start does not fail (issue 14 item 1, docs/performance.md).

- `sitl_plant.vehicle.jit.compiling` in a real child process with a fresh NUMBA_CACHE_DIR: a progress line at
  once and a closing line while numba compiles; nothing on the second run with the same (now warm) directory.
- `offboard --udp` started before the plant says every CONNECT_NOTICE_PERIOD_S that it waits for the vehicle's
  heartbeat, and flies once a real `sitl-plant` process starts late (real UDP on loopback).
"""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
from plant_harness import REPO, PlantProcess
from test_offboard_flight import finish, offboard, wait_line

from offboard.flight.core.flight_types import EXIT_OK
from sitl_plant import model
from sitl_plant.vehicle import jit, rotations

CHILD = """
import numpy as np
from sitl_plant.vehicle import jit, rotations
with jit.compiling("the test's", [rotations]):
    rotations.quat_to_rotmat(np.array([1.0, 0.0, 0.0, 0.0]))
"""


def run_child(cache_dir) -> str:
    res = subprocess.run([sys.executable, "-c", CHILD], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), "NUMBA_CACHE_DIR": str(cache_dir)})
    assert res.returncode == 0, res.stderr
    return res.stderr


def test_a_cold_cache_is_announced_with_progress_and_a_warm_one_is_silent(tmp_path):
    total = len(jit.kernels([rotations]))
    lines = run_child(tmp_path).splitlines()
    assert lines[0] == f"compiling the test's kernels (first run only) 0/{total} ..."
    assert lines[-1].startswith("compiled the test's kernels in ") and len(lines) >= 2
    assert run_child(tmp_path) == ""                    # the same cache directory, now warm


def test_inline_kernels_are_not_counted_and_a_called_kernel_is_cached():
    inline = [k for k in vars(model).values() if getattr(k, "targetoptions", {}).get("inline") == "always"]
    assert inline and not set(map(id, inline)) & set(map(id, jit.kernels([model])))
    rotations.quat_to_rotmat(np.array([1.0, 0.0, 0.0, 0.0]))
    assert jit.is_cached(rotations.quat_to_rotmat)      # compiled in this process (or loaded from the cache)


def test_the_app_waits_for_a_plant_that_starts_late_and_says_so(tmp_path):
    plant = PlantProcess(tmp_path, "--lockstep")
    app = offboard(*plant.app_link(), "--lockstep", "--trajectory", "hover:z=1", "--duration", "1")
    try:
        waited = wait_line(app, r"waiting for the vehicle's heartbeat .*sitl-plant may still be compiling")
    except BaseException:
        app.kill()
        raise
    with plant:                                         # the plant starts only now, after the app waited 5 s
        rc, out, err = finish(app)
    assert rc == EXIT_OK, "".join(waited) + out + err
    assert "landed and disarmed" in out and "Traceback" not in err


def test_two_lines_written_at_once_are_both_read_before_the_deadline():
    """A cold plant prints "compiled ..." and its banner back to back, then nothing: the harness's line reader must
    return the second line although select() sees no more output (a buffered readline() kept it and timed out)."""
    import time

    from plant_harness import read_line
    child = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.stderr.write('compiled x\\nsitl-plant y\\n');"
                              " sys.stderr.flush(); time.sleep(30)"], stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)                                   # both lines are in the pipe before the first read
        deadline = time.monotonic() + 5.0
        assert read_line(child.stderr, deadline) == "compiled x\n"
        assert read_line(child.stderr, deadline) == "sitl-plant y\n"
        assert time.monotonic() < deadline
    finally:
        child.kill()
        child.wait()


def test_warm_is_from_the_kernels_a_warm_up_used_not_every_kernel_of_its_modules(tmp_path, monkeypatch):
    """`scenarios run` asks `jit.warm` whether the flights' warm-ups would compile: a kernel of their modules that
    no flight ever compiles (an in-process batch form) is never cached and must not make it say "compiling" on
    every run (issue 27 item 7). Before any warm-up ran here: unknown (None), treated as cold."""
    import io

    from sitl_plant.vehicle import jit
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    from sitl_plant.vehicle import mixer
    modules = (mixer,)
    assert jit.warm("the test's", modules) is None
    import numpy as np
    from sitl_plant.vehicle.mixer import Mixer
    from sitl_plant.vehicle.params import load_vehicle
    with jit.compiling("the test's", modules, stream=io.StringIO()):
        Mixer(load_vehicle("os4")).normalise(np.array([10.0]), np.zeros((1, 3)))   # uses some kernels only
    unused = [k for k in jit.kernels(modules) if not k.overloads]
    assert unused                                                    # kernels of the module this warm-up never ran
    assert jit.warm("the test's", modules) is True                  # warm all the same: not what the warm-up used


def test_demo_relays_the_plants_lines_as_they_come_while_the_app_compiles(monkeypatch):
    """On a cold `offboard demo` the plant's compile progress came all at once after the app's own warm-up, which
    held the event loop (issue 27 item 7). The plant is a real process here that prints a line every 0.2 s and
    exits; the app's warm-up is replaced by a 1.5 s blocking sleep (a cold numba compile cannot be had on demand
    in a test; that is what it stands for). Each plant line must be relayed within a moment of being printed."""
    import asyncio

    from offboard.cli import demo
    from offboard.controllers.registry import make_controller
    from offboard.flight.core.flight_types import FlightSetup
    from offboard.trajectories.spec import from_spec
    from sitl_plant.vehicle.params import load_vehicle

    nominal = load_vehicle("os4")
    setup = FlightSetup(endpoint="udpin:127.0.0.1:0", nominal=nominal, controller=make_controller("amrise", nominal),
                        trajectory=from_spec("hover:z=2"), duration_s=1.0, connect_timeout_s=5.0)
    warm = {}

    def slow_warm_up(_setup):
        warm["start"] = time.monotonic()
        time.sleep(1.5)
        warm["end"] = time.monotonic()
    monkeypatch.setattr(demo, "warm_up", slow_warm_up)
    plant = [sys.executable, "-c", "import time\nfor i in range(4):\n    print(f'compiling {i}/4', flush=True)\n"
                                   "    time.sleep(0.2)"]
    got: list[tuple[float, str]] = []
    outcome, _ = asyncio.run(demo.run_demo(setup, plant, None, lambda line: got.append((time.monotonic(), line))))
    relayed = [t for t, line in got if line.startswith("plant: compiling")]
    assert len(relayed) == 4
    assert relayed[0] < warm["end"] - 0.5 and relayed[2] < warm["end"]     # during the app's warm-up, not after it
    assert outcome.code == demo.EXIT_NO_VEHICLE                      # the fake plant never flew: said so
