"""Plant speed: single-vehicle Plant.step calls (as the server makes them), batch vehicle-steps, numba compile.

Run: .venv/bin/python bench/bench_plant.py   (prints medians over repeats; targets from issue 2:
>= 80,000 single-vehicle steps/s through Plant.step, >= 2,000,000 vehicle-steps/s at N = 1000)
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sitl_plant import disturbances as dist  # noqa: E402
from sitl_plant.model import Plant, hover_state  # noqa: E402
from sitl_plant.vehicle.params import load_vehicle  # noqa: E402
from sitl_plant.uncertainty import sample_uncertainty  # noqa: E402

REPEATS = 7
FIRST_CALL = """
import time, numpy as np
t0 = time.perf_counter()
from sitl_plant.model import Plant, hover_state
from sitl_plant.vehicle.params import load_vehicle
p = load_vehicle("os4")
plant = Plant(p, x0=hover_state(p))
plant.step(np.full(4, p.hover_motor_speed_rad_s)); plant.derivatives(); plant.specific_force_flu(); plant.wrench()
print(time.perf_counter() - t0)
"""


def median_rate(run, work: int) -> tuple[float, float]:
    """Medians of `work / seconds` over REPEATS calls of `run()` (after a warm-up call): wall clock and process CPU
    time (the machine is shared; CPU time is less disturbed by other jobs)."""
    run()
    wall, cpu = [], []
    for _ in range(REPEATS):
        t0, c0 = time.perf_counter(), time.process_time()
        run()
        wall.append(work / (time.perf_counter() - t0))
        cpu.append(work / (time.process_time() - c0))
    return statistics.median(wall), statistics.median(cpu)


def show(label: str, rates: tuple[float, float], unit: str) -> None:
    print(f"{label:<56}{rates[0]:12,.0f} {unit} (wall)  {rates[1]:12,.0f} (CPU time)")


def first_call_seconds(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", FIRST_CALL], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def single_vehicle(disturbance) -> float:
    p = load_vehicle("os4")
    plant = Plant(p, x0=hover_state(p), disturbance=disturbance)
    u = np.full((1, 4), p.hover_motor_speed_rad_s)
    steps = 20_000

    def run():
        for _ in range(steps):
            plant.step(u)
    return median_rate(run, steps)


def inside_kernel() -> float:
    p = load_vehicle("os4")
    plant = Plant(p, x0=hover_state(p))
    u = np.full(4, p.hover_motor_speed_rad_s)
    return median_rate(lambda: plant.step(u, 100_000), 100_000)


def batch(n: int, steps_per_call: int, disturbed: bool) -> float:
    nominal = load_vehicle("os4")
    params, _ = sample_uncertainty(nominal, 0.1, n, seed=1)
    disturbance = [dist.paper_sinusoid(0.5, 0.0) + dist.gusts((0.2, 0.2, 0.1), 0.5, seed=i, duration_s=60.0)
                   for i in range(n)] if disturbed else None
    plant = Plant(params, x0=np.concatenate([hover_state(q) for q in params]), disturbance=disturbance)
    u = plant.x[:, 13:17].copy()
    calls = max(1, 100 // steps_per_call)

    def run():
        for _ in range(calls):
            plant.step(u, steps_per_call)
    return median_rate(run, n * steps_per_call * calls)


def main() -> None:
    with tempfile.TemporaryDirectory() as cache:
        cold = first_call_seconds(cache)
        warm = first_call_seconds(cache)
    print(f"numba first call, empty cache (compile): {cold:.2f} s; with the cache=True files: {warm:.2f} s "
          f"(import + load + first step, fresh process)")
    gusty = dist.paper_sinusoid(0.5, 0.0) + dist.gusts((0.2, 0.2, 0.1), 0.5, seed=1)
    show("single vehicle, Plant.step one call per 1 ms step:", single_vehicle(None), "steps/s")
    show("  same, paper sinusoid + gusts on:", single_vehicle(gusty), "steps/s")
    show("single vehicle, 100k steps inside one kernel call:", inside_kernel(), "steps/s")
    show("batch N=1000, 100 steps per call:", batch(1000, 100, False), "vehicle-steps/s")
    show("batch N=1000, 1 step per call:", batch(1000, 1, False), "vehicle-steps/s")
    show("batch N=1000, 100 steps per call, sinusoid + gusts:", batch(1000, 100, True), "vehicle-steps/s")

if __name__ == "__main__":
    main()
