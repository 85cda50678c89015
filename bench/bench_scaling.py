"""Scaling of the execution engine (scenarios.engine): a Monte Carlo of uncertain vehicles on the paper's helix
with the adaptive MRISE, in this process and on local Dask clusters of 1 and 2 workers.

    .venv/bin/python bench/bench_scaling.py [--vehicles 10000] [--duration 30] [--mavlink]

The same chunks (scenarios.sweep.chunks: a function of the grid only) run on every engine, and their rows are
checked equal, so the walls compare like with like. Printed:
- serial: Engine(jobs=1), every chunk in this process;
- 1 worker / 2 workers: LocalCluster start-up (with the per-worker kernel warm-up) apart, then the map's wall;
- scaling: wall(1 worker) / wall(2 workers) (target >= 1.8 on 2 cores);
- engine overhead: workers x wall against the seconds the workers spent inside the tasks (Dask's task stream),
  in the same run, and (wall(1 worker) - wall(serial)) / wall(serial) across runs (target < 5 %);
- --mavlink (long: about an hour on 2 loaded cores): `scenarios sweep --mavlink --jobs 2`, the 320 flights.
The load average is printed: on a shared 2-core machine these are ratios within one run, not absolute speeds.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from distributed import get_task_stream  # noqa: E402

from scenarios import sweep  # noqa: E402
from scenarios.engine import Engine  # noqa: E402
from scenarios.schema import find_scenario, load_scenario  # noqa: E402


def monte_carlo_grid(vehicles: int, duration_s: float) -> sweep.Grid:
    """`vehicles` uncertain vehicles (10 % on every parameter, one seed each) x duration_s of the helix, adaptive
    MRISE, no disturbance: the paper's sweep scenario cut down to one cell."""
    base = load_scenario(find_scenario("paper_sweep"))
    base = dataclasses.replace(base, sweep=dataclasses.replace(base.sweep, windows_s=((5.0, duration_s),)))
    return sweep.grid_from_scenario(base, controllers=("amrise",), levels=(0.1,), disturbance=("off",),
                                    seeds=vehicles, duration_s=duration_s)


def _timed_map(engine: Engine, grid: sweep.Grid) -> tuple[float, list[dict]]:
    engine.warm(sweep.warm_kernels)
    t0 = time.perf_counter()
    rows = sweep.run_in_process(grid, engine)
    return time.perf_counter() - t0, rows


def _line(label: str, text: str) -> None:
    print(f"{label:<34} {text} (load {os.getloadavg()[0]:.1f})", flush=True)


def bench_engines(vehicles: int, duration_s: float) -> None:
    grid = monte_carlo_grid(vehicles, duration_s)
    n_chunks = len(sweep.chunks(grid))
    print(f"{vehicles} vehicles x {duration_s:g} s, adaptive MRISE, {n_chunks} chunks of "
          f"<= {sweep.TASK_VEHICLE_S:g} vehicle-s; {os.cpu_count()} CPUs", flush=True)
    with Engine.open(1) as serial:
        t_serial, reference = _timed_map(serial, grid)
    _line("serial (in-process)", f"{t_serial:7.1f} s, {t_serial / n_chunks:.2f} s per chunk")
    walls = {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        with Engine.open(workers, dashboard=False, in_process=False) as engine:
            engine.warm(sweep.warm_kernels)
            start = time.perf_counter() - t0
            with get_task_stream(engine.client) as stream:
                walls[workers], rows = _timed_map(engine, grid)
            busy = _compute_s(stream.data)
        assert repr(rows) == repr(reference), f"{workers} worker(s): rows differ from the serial run"   # NaN too
        _line(f"local cluster, {workers} worker(s)", f"{walls[workers]:7.1f} s (+ {start:.1f} s start-up); tasks "
                                                     f"computing {busy:.1f} s, overhead "
                                                     f"{100 * (workers * walls[workers] - busy) / busy:+.1f} %")
    _line("scaling 2 workers / 1 worker", f"{walls[1] / walls[2]:.2f}x (target >= 1.8x)")
    _line("engine vs serial (1 worker)", f"{100 * (walls[1] - t_serial) / t_serial:+.1f} % of the serial wall "
                                         f"(target < 5 %)")


def _compute_s(stream: list[dict]) -> float:
    """Seconds the workers spent inside the chunk tasks (Dask's task stream): the rest of workers x wall is the
    engine's overhead (shipping tasks and results, scheduling, idle workers at the end), measured in one run."""
    return sum(ss["stop"] - ss["start"] for t in stream if str(t["key"]).startswith("sweep-chunk")
               for ss in t["startstops"] if ss["action"] == "compute")


def bench_mavlink_sweep(jobs: int) -> None:
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "scenarios.cli", "sweep", "--mavlink", "--jobs", str(jobs),
                              "--out", out], cwd=REPO, capture_output=True, text=True)
        _line(f"MAVLink sweep, {jobs} workers", f"{time.perf_counter() - t0:7.1f} s (exit {res.returncode})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=10_000)
    p.add_argument("--duration", type=float, default=30.0, help="flight length [s]")
    p.add_argument("--mavlink", action="store_true", help="also the 320-flight MAVLink sweep (about an hour)")
    args = p.parse_args()
    bench_engines(args.vehicles, args.duration)
    if args.mavlink:
        bench_mavlink_sweep(2)


if __name__ == "__main__":
    main()
