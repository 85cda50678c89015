"""The first `offboard demo` after install against a warm one, in the same run (issue 14 item 1).

A cold run gets a fresh NUMBA_CACHE_DIR (numba honours it: nothing of the tree's cache is used or touched), the
warm run the same directory right after. Per run: the wall time, the time to the first "compiling" line (either
process's; the plant's come relayed on stdout) and the flight summary, which must be the same to the digit in
lockstep. The ratio cold / warm is the figure (target <= 2x); docs/performance.md holds the result.

    .venv/bin/python bench/bench_cold_start.py [--duration 30] [--warm-runs 1]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMPARED = ("offboard: tracking", "offboard: timing")   # summary lines that must match to the digit in lockstep


def run_demo(cache_dir: str, duration_s: float) -> dict:
    """One `offboard demo --no-log` with its numba cache in `cache_dir`: wall [s], first compiling line [s]."""
    cmd = [sys.executable, "-m", "offboard.cli", "demo", "--no-log", "--app-port", "0", "--plant-port", "0",
           "--gcs-port", "0", "--duration", repr(duration_s)]
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first: list[float] = []
    lines: dict[str, list[str]] = {"out": [], "err": []}

    def read(stream, name: str) -> None:
        for line in stream:
            if "compiling " in line and not first:
                first.append(time.perf_counter() - t0)
            lines[name].append(line)

    readers = [threading.Thread(target=read, args=(proc.stdout, "out")),
               threading.Thread(target=read, args=(proc.stderr, "err"))]
    for r in readers:
        r.start()
    rc = proc.wait()
    wall = time.perf_counter() - t0
    for r in readers:
        r.join()
    summary = [ln for ln in lines["out"] if ln.startswith(COMPARED)]
    return {"rc": rc, "wall_s": wall, "first_compiling_s": first[0] if first else None, "summary": summary,
            "stderr": "".join(lines["err"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="the demo's trajectory phase [s] (its default)")
    ap.add_argument("--warm-runs", type=int, default=1)
    ap.add_argument("--label", default="", help="e.g. 'loaded machine' (printed with the result)")
    ap.add_argument("--cache-dir", help="an empty or new directory for the cache, kept afterwards (default: a "
                                        "temporary one)")
    args = ap.parse_args()
    if args.cache_dir and Path(args.cache_dir).exists() and any(Path(args.cache_dir).iterdir()):
        ap.error(f"--cache-dir {args.cache_dir}: not empty, so not a cold start")
    with tempfile.TemporaryDirectory(prefix="numba-cold-") as tmp:
        cache = args.cache_dir or tmp
        cold = run_demo(cache, args.duration)
        warm = [run_demo(cache, args.duration) for _ in range(args.warm_runs)]
    for name, r in [("cold", cold)] + [(f"warm {i + 1}", w) for i, w in enumerate(warm)]:
        first = "none" if r["first_compiling_s"] is None else f"{r['first_compiling_s']:.1f} s"
        print(f"{name}: exit {r['rc']}, wall {r['wall_s']:.1f} s, first 'compiling' line {first}")
        if r["rc"] != 0:
            print(r["stderr"])
    best = min(w["wall_s"] for w in warm)
    same = all(w["summary"] == cold["summary"] for w in warm)
    print(f"cold / warm = {cold['wall_s'] / best:.2f}x (target <= 2x); summaries identical: {same}"
          f"{'; ' + args.label if args.label else ''}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print("".join(cold["summary"]), end="")


if __name__ == "__main__":
    main()
