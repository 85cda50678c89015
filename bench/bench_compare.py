"""Wall time of the whole fair comparison (issues 15, 25): each controller's tuning run, then `scenarios compare`.

    .venv/bin/python bench/bench_compare.py [--budget N] [--controllers amrise,mrise,px4,se3,se3i,indi] [--jobs 2]
    .venv/bin/python bench/bench_compare.py --install      # the regeneration: tuned files and docs written
    .venv/bin/python bench/bench_compare.py --quick        # one trial per controller and a one-cell comparison

Tuning: `scenarios tune CONTROLLER --batch 8 --seed 0 --jobs J --also-try TUNED` per controller (the documented
command of docs/paper-comparison.md; the budget is the tuner's own, growing with the search dimension, unless
--budget; TUNED the shipped tuned file, flown after the start so that a regeneration never ends worse than it
under the current law and objective), one after the other on a local Dask cluster of J workers. Without --install each writes into a temporary folder (the
shipped tuned files are not touched) and the comparison (`scenarios compare --jobs J`, every row, no --docs) runs
on the shipped tuned files; with --install the tuned files go to offboard/controllers/gains/tuned/ and the comparison
runs on
them with --docs (docs/paper-comparison.md, the README's table and the figure regenerated): one invocation is the
whole regeneration. Target (issues 15, 25): the whole, tuning included, under 30 minutes on 2 cores. `--quick`
(budget 1, and a comparison of 2 vehicles at 0 % without the disturbance, 6 s, no isolation rows) tries the
script in about a minute. Each measurement is a whole CLI process (imports and numba cache loads included); the
load average is printed with each line, since other work on a 2-core machine moves these numbers a lot: compare
them only with a floor measured in the same run (/work/shared/bench/). Each tuner's last lines (its objectives,
its stability check) are printed under its time.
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


def _in_repo(path: Path) -> str:
    """A path as the tuner's command line gets it: relative to the repository (the CLI runs there) when inside it, so
    that the provenance a tuned file records is the same on every checkout."""
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


FAILED: list[str] = []                # the steps that exited non-zero: the total is then not a measurement


def _timed(label: str, args: list[str], tail: int = 0) -> float:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", *args], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    wall = time.perf_counter() - t0
    print(f"{label:<48} {wall:8.1f} s  (exit {res.returncode}; load {load:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after)", flush=True)
    for line in res.stdout.strip().splitlines()[-tail:] if tail else []:
        print(f"    {line}", flush=True)
    if res.returncode != 0:
        FAILED.append(label.split(" (")[0])
        print(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "(no stderr)", flush=True)
    return wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", type=int, default=None,
                   help="tuning trials per controller (default: the tuner's, growing with the dimension)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="controllers to tune (comma-separated)")
    p.add_argument("--jobs", type=int, default=2, help="workers of the comparison (default 2)")
    p.add_argument("--quick", action="store_true", help="budget 1 and a one-cell comparison: a try in minutes")
    p.add_argument("--no-compare", action="store_true", help="time the tuning runs only")
    p.add_argument("--install", action="store_true",
                   help="write the tuned files into offboard/controllers/gains/tuned/ and regenerate the docs "
                        "(compare --docs)")
    args = p.parse_args()
    budget = 1 if args.quick else args.budget
    controllers = [c for c in args.controllers.split(",") if c]
    unknown = sorted(set(controllers) - set(CONTROLLERS))
    if unknown or (budget is not None and budget < 1) or args.jobs < 1:
        p.error(f"--controllers: unknown {', '.join(unknown)}" if unknown else "--budget and --jobs: must be >= 1")
    if args.install and args.quick:
        p.error("--install and --quick: a quick run would install one-trial gains")
    print(f"bench_compare: {os.cpu_count()} cores, tuning budget {budget or 'the tuner default'}"
          f"{' (quick)' if args.quick else ''}{', installing' if args.install else ''}", flush=True)
    total = 0.0
    tuned_dir = REPO / "offboard" / "controllers" / "gains" / "tuned"
    with tempfile.TemporaryDirectory() as tmp:
        for c in controllers:
            out = tuned_dir / f"{c}.toml" if args.install else Path(tmp) / f"{c}.toml"
            shown = tuned_dir / f"{c}.toml"     # the shipped tuned file: flown after the start (--also-try)
            total += _timed(f"tune {c} (budget {budget or 'default'}, batch 8, jobs {args.jobs})",
                            ["tune", c, *(["--budget", str(budget)] if budget else []), "--batch", "8", "--seed", "0",
                             "--jobs", str(args.jobs), "--no-dashboard", "--out", _in_repo(out),
                             *(["--also-try", _in_repo(shown)] if shown.exists() and not args.quick else [])], tail=2)
        if not args.no_compare:
            total += _timed(f"compare (jobs {args.jobs}{', quick grid' if args.quick else ''}"
                            f"{', --docs' if args.install else ''})",
                            ["compare", "--jobs", str(args.jobs), "--no-dashboard",
                             "--out", _in_repo(REPO / "runs" / "bench_compare" if args.install else Path(tmp) / "cmp"),
                             *(["--docs"] if args.install else []), *(QUICK_COMPARE if args.quick else [])], tail=1)
    if FAILED:                            # a step that failed did not do its work: no verdict on the time
        verdict = f"; FAILED: {', '.join(FAILED)} exited non-zero, so the total measures nothing"
    elif args.quick or args.no_compare:
        verdict = ""
    else:
        verdict = f"; target {TARGET_S:.0f} s: {'met' if total < TARGET_S else 'NOT met'} ({total / TARGET_S:.2f} of it)"
    print(f"{'total':<48} {total:8.1f} s{verdict}", flush=True)
    return 1 if FAILED else 0


if __name__ == "__main__":
    sys.exit(main())
