"""Wall time of the whole fair comparison (issue 15): each controller's tuning run, then `scenarios compare`.

    .venv/bin/python bench/bench_compare.py [--budget 48] [--controllers amrise,mrise,px4,se3,se3i,indi] [--jobs 2]
    .venv/bin/python bench/bench_compare.py --quick        # one trial per controller and a one-cell comparison

Tuning: `scenarios tune CONTROLLER --budget B --batch 8 --seed 0 --jobs 1` per controller (the documented
command of docs/paper-comparison.md), one after the other, each writing into a temporary folder (the shipped
tuned files are not touched). Comparison: `scenarios compare --jobs J` over every row (on the shipped tuned files,
without --docs). Target (issue 15): the whole, tuning included, under 30 minutes on 2 cores (measured piecewise in
docs/paper-comparison.md, "Wall times": about 17 minutes, loaded). `--quick` (budget 1, and a comparison of 2
vehicles at 0 % without the disturbance, 6 s, no isolation rows) tries the script in under a minute. Each measurement is a whole CLI process (imports and numba
cache loads included); the load average is printed with each line, since other work on a 2-core machine moves
these numbers a lot: compare them only with a floor measured in the same run (/work/shared/bench/).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from offboard.controllers.registry import SHIPPED  # noqa: E402

CONTROLLERS = tuple(SHIPPED)          # every shipped controller is a tuned row (the registry's names)
TARGET_S = 30 * 60.0
QUICK_COMPARE = ["--levels", "0", "--settings", "off", "--vehicles", "2", "--duration", "6", "--no-isolation"]


def _timed(label: str, args: list[str]) -> float:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", *args], cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    print(f"{label:<48} {wall:8.1f} s  (exit {res.returncode}; load {load:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after)", flush=True)
    if res.returncode != 0:
        print(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "(no stderr)", flush=True)
    return wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", type=int, default=48, help="tuning trials per controller (default 48)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="controllers to tune (comma-separated)")
    p.add_argument("--jobs", type=int, default=2, help="workers of the comparison (default 2)")
    p.add_argument("--quick", action="store_true", help="budget 1 and a one-cell comparison: a try in minutes")
    p.add_argument("--no-compare", action="store_true", help="time the tuning runs only")
    args = p.parse_args()
    budget = 1 if args.quick else args.budget
    controllers = [c for c in args.controllers.split(",") if c]
    unknown = sorted(set(controllers) - set(CONTROLLERS))
    if unknown or budget < 1 or args.jobs < 1:
        p.error(f"--controllers: unknown {', '.join(unknown)}" if unknown else "--budget and --jobs: must be >= 1")
    print(f"bench_compare: {os.cpu_count()} cores, tuning budget {budget}{' (quick)' if args.quick else ''}",
          flush=True)
    total = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for c in controllers:
            total += _timed(f"tune {c} (budget {budget}, batch 8, jobs 1)",
                            ["tune", c, "--budget", str(budget), "--batch", "8", "--seed", "0", "--jobs", "1",
                             "--out", str(Path(tmp) / f"{c}.toml")])
        if not args.no_compare:
            total += _timed(f"compare (jobs {args.jobs}{', quick grid' if args.quick else ''})",
                            ["compare", "--jobs", str(args.jobs), "--no-dashboard", "--out", str(Path(tmp) / "cmp"),
                             *(QUICK_COMPARE if args.quick else [])])
    verdict = "" if args.quick or args.no_compare else (
        f"; target {TARGET_S:.0f} s: {'met' if total < TARGET_S else 'NOT met'} ({total / TARGET_S:.2f} of it)")
    print(f"{'total':<48} {total:8.1f} s{verdict}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
