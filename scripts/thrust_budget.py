"""The share of each uncertain vehicle's maximum thrust that the comparison's helix and disturbance ask for.

    .venv/bin/python scripts/thrust_budget.py --level 0.3 --seeds 300004,300016,300020,300013

Per seed (`offboard.sim.inputs.true_vehicles(os4, level, 1, seed)`, the comparison's draws): the hover share
m g / T_max, the largest share the trajectory alone asks for, the largest with the disturbance (the realistic
protocol's 0.5 N step at 15 s of trajectory time), and the time above 95 %, over the comparison's window (5-30 s after the
take-off). What is left below 100 % is all the roll, pitch and yaw torque can use (offboard/analysis/thrust_budget.py).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from offboard.analysis.thrust_budget import thrust_budget
from offboard.controllers.metrics import MetricsError as SimulationError
from offboard.sim.inputs import disturbance_from_spec, true_vehicles
from offboard.sim.protocol import get_protocol
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", type=float, default=0.3, help="uncertainty fraction (default 0.3)")
    parser.add_argument("--seeds", default="300004,300016,300020,300013", help="comma-separated vehicle seeds")
    parser.add_argument("--trajectory", default="helix:z=2")
    parser.add_argument("--disturbance", default="paper:0.5:15")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    nominal, protocol = load_vehicle("os4"), get_protocol("realistic")
    try:
        trajectory = WithTakeoff(from_spec(args.trajectory))
        off = trajectory.takeoff_duration_s
        disturbance = disturbance_from_spec(args.disturbance, protocol, off)
    except (TrajectoryError, SimulationError) as exc:
        parser.error(str(exc))
    t = np.arange(off + 5.0, off + 30.0, 0.01)
    print("| draw | hover / T_max | helix alone | with the disturbance | time above 95 % |")
    print("|---|---|---|---|---|")
    for seed in seeds:
        true = true_vehicles(nominal, args.level, 1, seed)
        vehicle = true[0] if isinstance(true, list) else true
        calm = thrust_budget(vehicle, trajectory, t)
        full = thrust_budget(vehicle, trajectory, t, disturbance)
        print(f"| {seed} | {100 * full.hover_share:.1f} % | {100 * calm.share.max():.1f} % | "
              f"up to {100 * full.share.max():.1f} % | {full.time_above(0.95):.1f} s of {t[-1] - t[0] + 0.01:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
