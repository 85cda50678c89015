"""Rates mode against actuator mode over MAVLink in lockstep: adaptive MRISE, `offboard demo` (plant subprocess).

Run: .venv/bin/python bench/bench_rates.py [--jobs 2] [--hover-s 15] [--helix-s 30] [-- extra demo arguments]
(the tree it flies is the one this file is in, so a copy in an older checkout measures that checkout).

Flies the hover (hover:z=2) and the helix (helix:z=2) once per setpoint mode and prints each flight's summary
figures (trajectory phase: position, velocity and attitude RMS) and the two targets of issue 18: hover attitude
RMS in rates mode <= 0.3 deg, helix position RMS in rates mode <= 1.5x actuator mode's. Lockstep, so the figures
are the simulated flight's and do not depend on the machine's load (only the wall time does). Exit 1 when a
flight fails or a target is missed. `--plant-arg=--uncertainty=0.1` (after --) flies an uncertain vehicle.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TRACKING = re.compile(r"position RMS ([\d.]+) m, max ([\d.]+) m; velocity RMS ([\d.]+) m/s; attitude RMS ([\d.]+) deg")
HOVER_ATT_MAX_DEG = 0.3           # issue 18, item 1
HELIX_RATIO_MAX = 1.5             # rates mode's helix position RMS over actuator mode's


def fly(trajectory: str, mode: str, duration_s: float, extra: list[str]) -> dict[str, float]:
    """One lockstep demo flight; its tracking figures, or SystemExit naming the flight."""
    with tempfile.TemporaryDirectory() as work:
        cmd = [sys.executable, "-m", "offboard.cli", "demo", "--app-port", "0", "--plant-port", "0", "--gcs-port", "0",
               "--no-log", "--trajectory", trajectory, "--mode", mode, "--duration", str(duration_s), *extra]
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=work,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    m = TRACKING.search(proc.stdout)
    if proc.returncode != 0 or m is None:
        raise SystemExit(f"{trajectory} in {mode} mode failed (exit {proc.returncode}):\n{proc.stdout}")
    return dict(zip(("pos_rms_m", "pos_max_m", "vel_rms_m_s", "att_rms_deg"), map(float, m.groups())))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2, help="flights at once (each lockstep pair pins one CPU)")
    ap.add_argument("--hover-s", type=float, default=15.0)
    ap.add_argument("--helix-s", type=float, default=30.0)
    ap.add_argument("extra", nargs="*", help="more `offboard demo` arguments (after --)")
    args = ap.parse_args()
    flights = [(traj, mode, secs) for traj, secs in (("hover:z=2", args.hover_s), ("helix:z=2", args.helix_s))
               for mode in ("actuator", "rates")]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = dict(zip(flights, pool.map(lambda f: fly(*f, args.extra), flights)))
    print(f"{'trajectory':10s} {'mode':9s} {'pos RMS [cm]':>12s} {'pos max [cm]':>12s} {'vel RMS [cm/s]':>14s} "
          f"{'att RMS [deg]':>13s}")
    for (traj, mode, _), r in results.items():
        print(f"{traj:10s} {mode:9s} {100 * r['pos_rms_m']:12.2f} {100 * r['pos_max_m']:12.2f} "
              f"{100 * r['vel_rms_m_s']:14.2f} {r['att_rms_deg']:13.2f}")
    by = {(traj, mode): r for (traj, mode, _), r in results.items()}
    hover_att = by["hover:z=2", "rates"]["att_rms_deg"]
    ratio = by["helix:z=2", "rates"]["pos_rms_m"] / by["helix:z=2", "actuator"]["pos_rms_m"]
    ok = hover_att <= HOVER_ATT_MAX_DEG and ratio <= HELIX_RATIO_MAX
    print(f"targets: rates hover attitude RMS {hover_att:.2f} deg (<= {HOVER_ATT_MAX_DEG}); rates / actuator helix "
          f"position RMS {ratio:.2f} (<= {HELIX_RATIO_MAX}): {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
