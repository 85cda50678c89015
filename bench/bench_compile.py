"""Where the cold start goes: each warm-up (the plant's, the app's) in a child process with a fresh numba cache
directory, numba's compile events recorded, per kernel its compile time (inclusive of the kernels compiled inside
it, first to last event) and its number of specialisations; the two children run at once, as in `offboard demo`. docs/performance.md ("Cold start") holds the result.

    .venv/bin/python bench/bench_compile.py [--only plant|app] [--top 15]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time
from numba.core import event
what = sys.argv[1]
t0 = time.perf_counter()
with event.install_recorder("numba:compile") as rec:
    if what == "plant":
        from sitl_plant.config import config_from_dict
        from sitl_plant.server import PlantServer
        server = PlantServer(config_from_dict({}))
        from sitl_plant.warm_up import warm_up
        warm_up(server.core, server.battery)
    else:
        from offboard.flight.warm_up import warm_up
        from offboard.cli.fly import add_fly_parser, flight_setup
        import argparse
        p = argparse.ArgumentParser(); sub = p.add_subparsers(); add_fly_parser(sub)
        args = p.parse_args(["fly", "--lockstep", "--trajectory", "helix:z=2", "--duration", "30"])
        warm_up(flight_setup(args, "udpin:127.0.0.1:0", True))
total = time.perf_counter() - t0
rows, open_ = {}, {}
for ts, ev in rec.buffer:
    d = ev.data["dispatcher"]
    key = f"{d.py_func.__module__}.{d.py_func.__qualname__}"
    sig = str(ev.data["args"])
    if ev.is_start:
        open_[(key, sig)] = ts
    else:
        r = rows.setdefault(key, {"s": 0.0, "sigs": set(), "inline": d.targetoptions.get("inline") == "always"})
        r["s"] += ts - open_.pop((key, sig)); r["sigs"].add(sig)
print(json.dumps({"total_s": total, "kernels": {k: {"s": v["s"], "signatures": len(v["sigs"]), "inline": v["inline"]}
                                                for k, v in rows.items()}}))
"""


def measure(whats: list[str]) -> dict[str, dict]:
    """Each warm-up in its own child, all at once (as `offboard demo` runs them), each with a fresh cache."""
    with tempfile.TemporaryDirectory(prefix="numba-cold-") as tmp:
        t0, procs = time.perf_counter(), {}
        for what in whats:
            env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, what))
            procs[what] = subprocess.Popen([sys.executable, "-c", CHILD, what], env=env, stdout=subprocess.PIPE,
                                           text=True)
        results = {}
        for what, proc in procs.items():
            out, _ = proc.communicate()
            if proc.returncode != 0:
                raise SystemExit(f"bench_compile: the {what} child failed (exit {proc.returncode}), see above")
            results[what] = json.loads(out.splitlines()[-1])
            results[what]["process_s"] = time.perf_counter() - t0
        return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("plant", "app"))
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    results = measure([args.only] if args.only else ["plant", "app"])
    names = [set(r["kernels"]) for r in results.values()]
    if len(names) == 2:
        print(f"compiled by both processes: {', '.join(sorted(names[0] & names[1])) or 'none'}")
    for what, r in results.items():
        ks = r["kernels"]
        print(f"{what}: warm-up {r['total_s']:.1f} s (process {r['process_s']:.1f} s), {len(ks)} kernels compiled, "
              f"{sum(k['signatures'] for k in ks.values())} specialisations")
        print("| kernel | compile [s] incl. callees | signatures | inline |\n|---|---:|---:|---|")
        for name, k in sorted(ks.items(), key=lambda kv: -kv[1]["s"])[:args.top]:
            print(f"| `{name}` | {k['s']:.2f} | {k['signatures']} | {'always' if k['inline'] else ''} |")
        print(json.dumps(r), file=sys.stderr)


if __name__ == "__main__":
    main()
