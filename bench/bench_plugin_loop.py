"""The in-process loop's cost for a controller without a fused kernel (issue 26): real-time factor of the 30 s
helix, N = 1, in one run: SE(3) on the fused loop and on the Python loop (the same law, `simulate(fused=...)`),
then the plugins that only have the Python loop (INDI, the worked example `examples/pd_controller.py`).

    .venv/bin/python bench/bench_plugin_loop.py [--repeat 3] [--duration 30]

Prints the best of `--repeat` runs per row (wall time of `simulate()` after a warm-up run, no time series kept
beyond the metrics) and the load average. Figures: docs/performance.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offboard.controllers.registry import make_controller  # noqa: E402
from offboard.sim.simulate import simulate  # noqa: E402
from offboard.trajectories.analytic import Helix  # noqa: E402
from sitl_plant.vehicle.params import load_vehicle  # noqa: E402

ROWS = (("se3", "se3", True), ("se3", "se3", False), ("indi", "indi", False),
        ("pd example", f"{REPO / 'examples' / 'pd_controller.py'}:make_pd", False))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    nominal = load_vehicle("os4")
    print(f"30 s helix -> real-time factor, N = 1, 500 Hz control, 1 kHz physics, best of {args.repeat} "
          f"(load before: {' '.join(f'{x:.2f}' for x in os.getloadavg())})")
    for label, name, fused in ROWS:
        simulate(make_controller(name, nominal), Helix(), true_params=nominal, duration_s=0.1, fused=fused)
        best = float("inf")
        for _ in range(args.repeat):
            ctrl = make_controller(name, nominal)
            t0 = time.perf_counter()
            simulate(ctrl, Helix(), true_params=nominal, duration_s=args.duration, fused=fused, record_every=0,
                     signals_every=0)
            best = min(best, time.perf_counter() - t0)
        print(f"  {label:11s} {'fused loop ' if fused else 'Python loop'}  {best:6.3f} s  "
              f"{args.duration / best:7.1f}x real time")
    print(f"load after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
