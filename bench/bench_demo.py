"""Wall time of `offboard demo` (the 30 s helix with adaptive MRISE, lockstep, plant subprocess), from the shell.

Run: .venv/bin/python bench/bench_demo.py [--repeats 5] [--duration 30] [-- extra demo arguments, e.g. --no-log]
Prints medians over the repeats of: start-up (process start -> vehicle connected, and -> OFFBOARD), the take-off,
the trajectory phase (the issue 6 target: under 3 s for 30 s, i.e. 10x real time or better), the landing, the
whole command, and the real-time factors. Each line of the demo is time-stamped on arrival here, so start-up
includes the interpreter, the imports and the plant's spawn. Targets: start-up under 2 s, trajectory under 3 s.
"""
from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = REPO / ".venv" / "bin" / "offboard"
MARKS = {"connected": re.compile(r"\] vehicle \d+/\d+ on "), "offboard": re.compile(r"\] mode OFFBOARD"),
         "armed": re.compile(r"\] armed$"), "track": re.compile(r"\] track: "),
         "done": re.compile(r"\] trajectory done"), "landed": re.compile(r"\] vehicle: Landing detected")}
SIM = re.compile(r"flown: ([\d.]+) s under control \(([\d.]+) s take-off, ([\d.]+) s trajectory\), landing ([\d.]+) s")
RMS = re.compile(r"position RMS ([\d.]+) m")


def run_once(extra: list[str], workdir: str) -> dict[str, float]:
    t0 = time.monotonic()
    proc = subprocess.Popen([str(OFFBOARD), "demo", "--app-port", "0", "--plant-port", "0", "--gcs-port", "0",
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir)
    seen: dict[str, float] = {}
    sim: dict[str, float] = {}
    for line in proc.stdout:
        now = time.monotonic() - t0
        for name, pattern in MARKS.items():
            if name not in seen and pattern.search(line):
                seen[name] = now
        if m := SIM.search(line):
            sim = dict(zip(("controlled", "takeoff", "track", "landing"), map(float, m.groups())))
        if m := RMS.search(line):
            sim["rms"] = float(m.group(1))
    code = proc.wait()
    seen["end"] = time.monotonic() - t0
    if code != 0 or len(seen) != len(MARKS) + 1:
        raise SystemExit(f"demo failed (exit {code}, saw {sorted(seen)})")
    return {"startup_connected": seen["connected"], "startup_offboard": seen["offboard"],
            "takeoff": seen["track"] - seen["armed"], "trajectory": seen["done"] - seen["track"],
            "landing": seen["landed"] - seen["done"], "total": seen["end"],
            "rt_trajectory": sim["track"] / (seen["done"] - seen["track"]),
            "rt_landing": sim["landing"] / max(seen["landed"] - seen["done"], 1e-9), "rms": sim.get("rms", float("nan"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("extra", nargs="*", help="more `offboard demo` arguments (after --)")
    args = ap.parse_args()
    extra = ["--duration", str(args.duration), *args.extra]
    with tempfile.TemporaryDirectory() as workdir:        # the demo writes flight.rrd into its working directory
        run_once(["--duration", "1"], workdir)     # not timed: a cold numba cache (a fresh clone, a moved file)
        runs = [run_once(extra, workdir) for _ in range(args.repeats)]
    med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    print(f"offboard demo {' '.join(extra)}: medians of {args.repeats} runs")
    print(f"  start-up: vehicle connected {med['startup_connected']:.2f} s, OFFBOARD {med['startup_offboard']:.2f} s "
          f"after the process started (target < 2 s)")
    print(f"  take-off {med['takeoff']:.2f} s; trajectory ({args.duration:g} s simulated) {med['trajectory']:.2f} s "
          f"= {med['rt_trajectory']:.1f}x real time (target < 3 s for 30 s)")
    print(f"  landing {med['landing']:.2f} s ({med['rt_landing']:.1f}x real time); whole command {med['total']:.2f} s")
    print(f"  position RMS over the trajectory {med['rms']:.4f} m")


if __name__ == "__main__":
    main()
