"""Controller update cost per call, measured inside the real closed loop (30 s of the helix, 500 Hz control).

    .venv/bin/python bench/bench_controllers.py [--n 1] [--duration 30]

Each `update()` is timed with perf_counter_ns; the script prints the median and the 90th percentile per call for
every registered controller (and per vehicle for --n > 1). A warm-up run compiles / loads the numba kernels first.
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


class Timed:
    """Delegates to a controller and records the wall time of each update() [ns]."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.ns = inner, inner.name, []

    def reset(self, n, t, est, ref):
        self.inner.reset(n, t, est, ref)

    def update(self, t, est, ref):
        t0 = time.perf_counter_ns()
        cmd = self.inner.update(t, est, ref)
        self.ns.append(time.perf_counter_ns() - t0)
        return cmd

    def signals(self):
        return self.inner.signals()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    nominal = load_vehicle("os4")
    params = sample_uncertainty(nominal, 0.1, args.n, seed=1)[0] if args.n > 1 else nominal
    print(f"update() per call, N = {args.n}, {args.duration:g} s helix, 500 Hz (median / p90 over all calls)")
    for name in CONTROLLERS:
        simulate(make_controller(name, nominal), Helix(), true_params=params, n=args.n, duration_s=0.1)   # warm-up
        timed = Timed(make_controller(name, nominal))
        simulate(timed, Helix(), true_params=params, n=args.n, duration_s=args.duration, record_every=0,
                 signals_every=0)
        ns = np.array(timed.ns[1:])
        med, p90 = np.median(ns) / 1e3, np.percentile(ns, 90) / 1e3
        extra = f"  ({med / args.n * 1e3:.0f} ns per vehicle)" if args.n > 1 else ""
        print(f"  {name:7s} median {med:8.2f} us   p90 {p90:8.2f} us{extra}")


if __name__ == "__main__":
    main()
