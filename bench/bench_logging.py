"""Cost of rerun logging: per control tick, on an in-process 250 Hz loop, and on a lockstep MAVLink flight.

    .venv/bin/python bench/bench_logging.py [--ticks 7500] [--repeats 5] [--lockstep 30]

Prints medians over the repeats (each a fresh recording in a temporary directory):
1. hooks, CPU time of the calling thread per tick (sends included): `FlightRecorder.on_tick` with every signal
   of the adaptive MRISE, the `Controller.signals()` call the app makes for it, `PlantRecorder.on_step` at 250 Hz
   on a real `Plant`; the worst single tick (a block taken); close() (footers + `rerun rrd merge`);
2. one-process closed loop (plant 4 x 1 ms RK4, sensors, controller, both hooks) with and without logging;
3. with --lockstep SECONDS: `offboard demo` (app and `sitl-plant` processes in lockstep, pinned to one CPU) with
   and without `--log`, interleaved: real-time factor of the controlled phase (take-off + trajectory, from the
   console timestamps) and CPU per control step of both processes together.
"""
from __future__ import annotations

import argparse
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from offboard.controllers.amrise import AdaptiveMrise
from offboard.controllers.gains import load_gains
from offboard.logs.recorder import FlightRecorder
from offboard.sim.sensors import SensorConfig, Sensors
from offboard.sim.simulate import initial_state
from offboard.trajectories.analytic import Helix
from sitl_plant.model import Plant
from sitl_plant.recording import PlantRecorder
from sitl_plant.vehicle.params import load_vehicle

CONTROL_DT = 0.004
PHYSICS_STEPS = 4
ROOT = Path(__file__).resolve().parents[1]


def _loop(ticks: int, folder: Path | None) -> dict[str, float]:
    """One closed loop of `ticks` control steps; with logging into `folder` when given. Times in seconds."""
    params = load_vehicle("os4")
    traj = Helix(centre_enu=(0.0, 0.0, 2.0))
    ctl = AdaptiveMrise(params.scaled(mass=0.1), load_gains("amrise"))
    ref = traj.sample(0.0)
    plant = Plant(params, x0=initial_state([params], ref, "on_trajectory"), ground=False)
    sensors = Sensors(SensorConfig(), 1)
    est = sensors.reset(plant)
    ctl.reset(1, 0.0, est, ref)
    app = plant_rec = None
    if folder is not None:
        app = FlightRecorder(folder / "flight.rrd")
        plant_rec = PlantRecorder.open(folder / "flight.plant.rrd", app.recording_id, params)
    cost = dict.fromkeys(("app", "signals", "plant", "worst_tick"), 0.0)
    link = {"messages_received": 0.0, "messages_sent": 0.0, "lost": 0.0, "signature_failures": 0.0,
            "latency_s": 2e-4, "loop_compute_s": 1e-4, "deadline_misses": 0.0}
    stats = lambda: link  # noqa: E731  (the app passes its link_stats method)
    clock = time.thread_time
    start, cpu0 = time.perf_counter(), time.process_time()
    for k in range(ticks):
        t = k * CONTROL_DT
        if k:
            ref, est = traj.sample(t), sensors.measure(plant, CONTROL_DT)
        cmd = ctl.update(t, est, ref)
        plant.step(cmd.motor_speed_cmd_rad_s, PHYSICS_STEPS)
        if app is not None:
            t0 = clock()
            ctl.signals()                 # what the slow path (a controller without signal_row) pays on top
            t1 = clock()
            link["messages_received"] += 2.0
            link["messages_sent"] += 1.0
            app.on_tick(t, est, ref, cmd, ctl, stats)   # as the app calls it
            t2 = clock()
            plant_rec.on_step(plant.t, plant)
            t3 = clock()
            cost["signals"] += t1 - t0
            cost["app"] += t2 - t1
            cost["plant"] += t3 - t2
            cost["worst_tick"] = max(cost["worst_tick"], t3 - t0)
    cost["loop"], cost["loop_cpu"] = time.perf_counter() - start, time.process_time() - cpu0
    if app is not None:   # the signals() calls are the bench's own, not the loop's
        cost["loop"] -= cost["signals"]
        cost["loop_cpu"] -= cost["signals"]
    if app is not None:
        t0 = time.perf_counter()
        plant_rec.close()
        cost["mb"] = app.close().path.stat().st_size / 1e6
        cost["close"] = time.perf_counter() - t0
    return cost


def in_process(ticks: int, repeats: int) -> None:
    _loop(50, None)   # compile the numba kernels outside the timings
    with tempfile.TemporaryDirectory() as tmp:
        _loop(50, Path(tmp))
    plain, logged = [], []
    for _ in range(repeats):
        plain.append(_loop(ticks, None))
        with tempfile.TemporaryDirectory() as tmp:
            logged.append(_loop(ticks, Path(tmp)))
    med = lambda rows, key: statistics.median(row[key] for row in rows)  # noqa: E731
    us = lambda rows, key: med(rows, key) / ticks * 1e6  # noqa: E731
    print(f"{ticks} ticks at {1 / CONTROL_DT:.0f} Hz ({ticks * CONTROL_DT:.0f} s simulated), median of {repeats}:")
    print(f"  app   FlightRecorder.on_tick        {us(logged, 'app'):7.2f} us/tick CPU (sends included)")
    print(f"  app   (controller.signals(), not called: the recorder copies its signal_row)  "
          f"{us(logged, 'signals'):5.2f} us/tick CPU")
    print(f"  plant PlantRecorder.on_step         {us(logged, 'plant'):7.2f} us/tick CPU (sends included)")
    print(f"  worst single tick, both hooks       {med(logged, 'worst_tick') * 1e3:7.2f} ms CPU")
    print(f"  close: footers + rerun rrd merge    {med(logged, 'close') * 1e3:7.1f} ms, merged file "
          f"{med(logged, 'mb'):.1f} MB")
    for name, rows in (("without", plain), ("with", logged)):
        print(f"  closed loop {name:7s} logging        {us(rows, 'loop'):7.1f} us/tick wall, "
              f"{us(rows, 'loop_cpu'):6.1f} us/tick CPU (all threads)")
    print(f"  in-process overhead                  {(med(logged, 'loop') / med(plain, 'loop') - 1) * 100:6.1f} % "
          f"wall (the loop itself is only ~20 us/tick)")


_STAMP = re.compile(r"^offboard: \[\s*([\d.]+) s\] (.*)$")


def _demo(seconds: float, log: Path | None) -> tuple[float, float, int]:
    """One `offboard demo` in lockstep: (controlled sim seconds / wall seconds, CPU s of both processes, steps)."""
    cmd = [sys.executable, "-m", "offboard.cli", "demo", "--duration", str(seconds), "--app-port", "0",
           "--plant-port", "0", "--gcs-port", "0"] + (["--log", str(log)] if log else ["--no-log"])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        raise RuntimeError(f"offboard demo failed: {(out.stderr or out.stdout).strip().splitlines()[-1]}")
    stamps = {}
    for line in out.stdout.splitlines():
        if m := _STAMP.match(line):
            for key in ("take-off:", "trajectory done"):
                if m.group(2).startswith(key):
                    stamps.setdefault(key, float(m.group(1)))
            if m.group(2).startswith("take-off:"):
                takeoff_s = float(re.search(r"take-off: ([\d.]+) s", m.group(2)).group(1))
    steps = int(re.search(r"timing: (\d+) control steps", out.stdout).group(1))
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return (takeoff_s + seconds) / (stamps["trajectory done"] - stamps["take-off:"]), cpu, steps


def lockstep(seconds: float, repeats: int) -> None:
    rows: dict[bool, list[tuple[float, float, int]]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for log in (False, True):
                rows[log].append(_demo(seconds, Path(tmp) / f"f{r}.rrd" if log else None))
    print(f"offboard demo, lockstep, {seconds:g} s helix, median of {repeats} (interleaved):")
    for log in (False, True):
        rtf = statistics.median(r for r, _, _ in rows[log])
        cpu = statistics.median(c / s * 1e6 for _, c, s in rows[log])
        print(f"  {'with --log' if log else 'no logging':10s}  real-time factor {rtf:5.2f}x   "
              f"CPU {cpu:6.1f} us per control step (app + plant, all threads)")
    rtf = [statistics.median(r for r, _, _ in rows[log]) for log in (False, True)]
    cpu = [statistics.median(c / s for _, c, s in rows[log]) for log in (False, True)]
    print(f"  overhead: real-time factor {(1 - rtf[1] / rtf[0]) * 100:.1f} %, CPU {(cpu[1] / cpu[0] - 1) * 100:.1f} %")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=7500, help="control ticks per run (7500 = 30 s at 250 Hz)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--lockstep", type=float, default=0.0, metavar="SECONDS",
                        help="also fly `offboard demo` with and without --log for this helix duration")
    args = parser.parse_args()
    in_process(args.ticks, args.repeats)
    if args.lockstep:
        lockstep(args.lockstep, args.repeats)


if __name__ == "__main__":
    main()
