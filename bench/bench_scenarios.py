"""Wall time of the shipped scenario suite over MAVLink and of the paper's sweep in-process (medians).

    .venv/bin/python bench/bench_scenarios.py [--repeats 3] [--only suite|sweep] [--jobs 1,2]

Suite: `scenarios run --all --no-record` (every shipped flight scenario, lockstep ones `jobs` at a time, each
pair of processes on its own CPU). Target: under 60 s. Sweep: `scenarios sweep` (4 controllers x 4 levels x 2
disturbance settings x 10 seeds = 320 flights of 30 s). Target: under 60 s. Each measurement is a whole CLI
process (imports and numba cache loads included), like a user or CI runs it. The machine's load average is
printed with each line: other work on a 2-core machine moves these numbers a lot.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _timed(args: list[str]) -> tuple[float, int]:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", *args], cwd=REPO, capture_output=True, text=True)
    return time.perf_counter() - t0, res.returncode


def _report(label: str, times: list[float], codes: list[int]) -> None:
    spread = f"min {min(times):.1f}, max {max(times):.1f}"
    print(f"{label:<44} median {statistics.median(times):6.1f} s ({spread}; exit {sorted(set(codes))}; "
          f"load {os.getloadavg()[0]:.1f})", flush=True)


def bench_suite(repeats: int, jobs: int) -> None:
    times, codes = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            t, code = _timed(["run", "--all", "--no-record", "--jobs", str(jobs), "--out", out])
        times.append(t)
        codes.append(code)
    _report(f"suite, {jobs} at a time", times, codes)


def bench_sweep(repeats: int, jobs: int) -> None:
    times, codes = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            t, code = _timed(["sweep", "--jobs", str(jobs), "--out", out])
        times.append(t)
        codes.append(code)
    _report(f"sweep 320 x 30 s in-process, {jobs} process(es)", times, codes)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", choices=("suite", "sweep"), default=None)
    p.add_argument("--jobs", default="1,2", help="comma-separated job counts to compare")
    args = p.parse_args()
    jobs = [int(j) for j in args.jobs.split(",")]
    print(f"{os.cpu_count()} CPUs, {args.repeats} repeats", flush=True)
    for j in jobs:
        if args.only in (None, "sweep"):
            bench_sweep(args.repeats, j)
        if args.only in (None, "suite"):
            bench_suite(args.repeats, j)


if __name__ == "__main__":
    main()
