"""In-process closed loop speed: real-time factor of one vehicle, and a batch of uncertain vehicles.

    .venv/bin/python bench/bench_closed_loop.py [--repeat 5] [--batch 1000] [--skip-batch] [--threads 1 2]

Single: 30 s of the paper's helix at 1 kHz physics / 500 Hz control with the default sensors and full recording
(every control step, signals every 10th), for every registered controller; prints the median wall time over
--repeat runs and the real-time factor 30 s / wall. Batch: --batch vehicles with +-10 % uniform parameter
uncertainty (seed 1), 30 s, adaptive MRISE, metrics only (no time series), one run after a warm-up per --threads
value (simulate(threads=...): the vehicles split over that many threads); the figure is physics steps per second
(2 per control step), comparable with ../shared/bench/plant_rk4.py --variants batch.
Wall and process CPU time are both printed: on a shared machine the CPU time is the better speed figure.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from offboard.controllers.registry import CONTROLLERS, make_controller  # noqa: E402
from offboard.sim.simulate import simulate  # noqa: E402
from offboard.trajectories.analytic import Helix
from sitl_plant.uncertainty import sample_uncertainty  # noqa: E402
from sitl_plant.vehicle.params import load_vehicle  # noqa: E402

DURATION_S = 30.0


def _wall(fn) -> tuple[float, float]:
    """(wall, CPU time of this process) [s]: on a shared machine the CPU time shows what an idle core would do."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    nominal = load_vehicle("os4")
    print(f"single vehicle, {DURATION_S:g} s helix, 1 kHz physics / 500 Hz control (median of {args.repeat})")
    for name in CONTROLLERS:
        run = lambda: simulate(make_controller(name, nominal), Helix(), true_params=nominal,  # noqa: E731
                               duration_s=DURATION_S)
        _wall(run)   # warm-up: loads the cached numba kernels
        walls, cpus = zip(*[_wall(run) for _ in range(args.repeat)])
        med, cpu = float(np.median(walls)), float(np.median(cpus))
        print(f"  {name:7s} {med:6.3f} s wall = {DURATION_S / med:6.1f}x real time   "
              f"(CPU {cpu:6.3f} s = {DURATION_S / cpu:6.1f}x)")
    if args.skip_batch:
        return
    params = sample_uncertainty(nominal, 0.1, args.batch, seed=1)[0]
    for threads in args.threads:
        simulate(make_controller("amrise", nominal), Helix(), true_params=params[:2 * threads], duration_s=0.1,
                 record_every=0, signals_every=0, threads=threads)
        result = {}
        wall, cpu = _wall(lambda: result.setdefault("r", simulate(
            make_controller("amrise", nominal), Helix(), true_params=params, duration_s=DURATION_S, record_every=0,
            signals_every=0, threads=threads)))
        r = result["r"]
        rms = r.metrics["15-30 s"]["pos_rms_m"] * 100
        physics = args.batch * DURATION_S / 1e-3
        print(f"batch: {args.batch} uncertain vehicles (+-10 %) x {DURATION_S:g} s, amrise, {threads} thread(s): "
              f"{wall:.1f} s wall (CPU {cpu:.1f} s), {physics / wall / 1e6:.2f} M vehicle physics steps/s; "
              f"diverged {r.diverged.sum()}, pos RMS 15-30 s median {np.nanmedian(rms):.2f} cm, "
              f"max {np.nanmax(rms):.2f} cm")


if __name__ == "__main__":
    main()
