"""Full-loop stability of MRISE gain files over the attitude effectiveness and the motor lag of the vehicles flown.

    .venv/bin/python scripts/effectiveness_stability.py [--gains FILE ...] [--level 0.3] [--ratios 0.5,...,1.7]

The tuner's gate (offboard/analysis/loop_stability.py) linearises the whole loop about hover over the motor-lag
range of the uncertainty level at the realistic protocol's delay, on the nominal vehicle's effectiveness. The
uncertain vehicles also differ in how much angular acceleration a unit of torque command gives (rotor thrust
coefficient x arm / inertia: 0.51-1.59 of nominal over the comparison's 30 draws at +-30 %, 0.54-1.67 with the torque
scale). This prints, per gain file and regime ("linear": lambda-hat = alpha_F = alpha_tau = 0; "small signal": the
tanh terms at their slope), the largest pole real part [1/s] at each ratio (rows) and lag (columns); > 0 is unstable.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from offboard.analysis.loop_stability import LINEAR, lag_grid_s, worst_real_grid
from offboard.controllers.gains import GainsError, load_gains
from offboard.sim.protocol import get_protocol
from sitl_plant.vehicle.params import load_vehicle

DEFAULT_GAINS = ("offboard/controllers/gains/tuned/amrise.toml", "offboard/controllers/gains/tuned/mrise.toml")


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or min(values) <= 0.0:
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", action="append", help="gain file or shipped name (repeatable; default the tuned "
                                                         "MRISE files)")
    parser.add_argument("--level", type=float, default=0.3, help="uncertainty fraction for the lag range (0.3)")
    parser.add_argument("--ratios", type=_floats, default=(0.5, 0.6, 0.75, 1.0, 1.25, 1.5, 1.7),
                        help="attitude effectiveness ratios (comma-separated)")
    args = parser.parse_args(argv)
    if not 0.0 <= args.level < 1.0:
        parser.error(f"--level: must be in [0, 1), got {args.level}")
    nominal, sensors = load_vehicle("os4"), get_protocol("realistic").sensors
    lags = lag_grid_s(nominal, args.level)
    for path in args.gains or DEFAULT_GAINS:
        try:
            gains = load_gains(path)
        except GainsError as exc:
            print(f"effectiveness_stability: {exc}", file=sys.stderr)
            return 2
        for regime, g in (("linear", gains.with_overrides(**LINEAR)), ("small signal", gains)):
            grid = worst_real_grid(g, nominal, lags, args.ratios, sensors)
            print(f"\n{path}, {regime}: largest pole real part [1/s]")
            print("| ratio \\ lag [ms] | " + " | ".join(f"{t * 1e3:.1f}" for t in lags) + " |")
            print("|---" * (len(lags) + 1) + "|")
            for r, row in zip(args.ratios, grid):
                print(f"| {r:g} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
            stable = [r for r, row in zip(args.ratios, grid) if np.max(row) < 0.0]
            print(f"stable at every lag for ratios {', '.join(f'{r:g}' for r in stable) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
