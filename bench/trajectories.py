"""Cost of one `sample(t)` per trajectory kind, and of building the minimum-snap and take-off solutions.

Run: .venv/bin/python bench/trajectories.py   (prints medians over repeats)
"""
from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from offboard.trajectories.analytic import FigureEight, Helix, Hover
from offboard.trajectories.minsnap import MinimumSnap
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.waypoints import load_waypoints

REPEATS, CALLS = 5, 400


def median_us(fn) -> float:
    runs = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for i in range(CALLS):
            fn(i)
        runs.append((time.perf_counter() - start) / CALLS * 1e6)
    return statistics.median(runs)


def main() -> None:
    square = load_waypoints(Path(__file__).parents[1] / "scenarios" / "files" / "square.toml")
    kinds = {"hover": Hover((0.0, 0.0, 2.0)), "helix": Helix(), "figure8": FigureEight(), "minsnap(square)": square,
             "takeoff+helix": WithTakeoff(Helix(centre_enu=(0.0, 0.0, 2.0)))}
    for name, traj in kinds.items():
        print(f"sample {name:16s} {median_us(lambda i: traj.sample(i * 1e-3)):7.1f} us")
    rng = np.random.default_rng(0)
    points = rng.uniform(-5.0, 5.0, (21, 3))
    print(f"build minsnap 20 segments {median_us(lambda i: MinimumSnap(points, average_speed_m_s=2.0)) :7.1f} us")
    helix = Helix(centre_enu=(0.0, 0.0, 2.0))
    print(f"build takeoff+helix (auto T) {median_us(lambda i: WithTakeoff(helix)) / 1e3:7.2f} ms")


if __name__ == "__main__":
    main()
