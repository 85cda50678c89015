"""The `scenarios` command (also `offboard scenario FILE...`, which is `scenarios run FILE...`).

    scenarios run FILE|NAME... [--all] [--out DIR] [ENGINE] [--no-record]
    scenarios sweep [FILE|NAME] [--controllers amrise,mrise] [--levels 0,0.1] [--disturbance off,on]
                    [--seeds 10] [--duration 30] [--out DIR] [ENGINE] [--mavlink] [--png FILE]
    ENGINE: [--jobs N | --cluster tls://HOST:8786 | --scheduler-file FILE] [--tls-ca-file F --tls-cert F
            [--tls-key F]] [--dashboard] (scenarios.engine: default a local Dask cluster of one worker per core,
            TLS with this run's certificates; --jobs 1 in this process)
    scenarios tune CONTROLLER [--budget 48] [--seed 0] [ENGINE]
    scenarios compare [--rows KEYS] [--levels 0,0.1,0.2,0.3] [--settings off,step,ramp] [--vehicles 30]
                      [--protocol realistic] [--out DIR] [--docs] [ENGINE]
    scenarios list
    scenarios check FILE|NAME...

Exit status: 0 every criterion passed; 1 a criterion failed (named on stderr); 2 a bad file, key or option (one
line, before anything runs); 130 interrupted (Ctrl-C: the children are stopped, finished scenarios are written).
`scenarios compare` has no pass criteria: a diverged flight is a measured result (counted in every table and on
its last line; the paper gains always diverge), so it exits 0 once the comparison ran.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mavlink_bridge.files import OutputFileError, check_output
from offboard.cli.fly import number_arg
from scenarios.engine import EngineError, TlsFiles
from scenarios.schema import MAX_DURATION_S, Scenario, ScenarioError, find_scenario, load_scenario, shipped_scenarios

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
DEFAULT_SWEEP = "paper_sweep"
# Batch sizes (issue 28: `compare --vehicles 1e9`, `sweep --seeds 1e9` allocated gigabytes in seconds, `tune --jobs
# 100000` was accepted). Each limit is far above what a run needs (the paper's sweep: 10 seeds; the comparison: 30
# vehicles; a tune: 24 trials of 8) and below what one machine can hold: a vehicle's state and results are a few
# kB per second flown, a trial a batch of flights, a local worker a process of about 150 MB.
MAX_VEHICLES = 10_000           # compare --vehicles: per cell
MAX_SEEDS = 10_000              # sweep --seeds: per cell
MAX_TRIALS = 10_000             # tune --budget
MAX_BATCH = 1_000               # tune --batch: trials asked and flown together
LOCAL_JOBS_PER_CORE = 4         # --jobs on a local cluster: more workers than this per core only queue for a CPU


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        sys.stderr.write(f"scenarios: error: {message}\n")
        sys.exit(EXIT_USAGE)


def _list(kind):
    def parse(text: str):
        try:
            return tuple(kind(item) for item in text.split(",") if item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None
    return parse


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def _timestamp_dir() -> Path:
    return Path("runs") / time.strftime("%Y%m%d-%H%M%S")


def _out_dir(path: Path) -> Path:
    """--out, created now (ScenarioError, one line, if it cannot be): not after the first flight."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScenarioError(f"--out {path}: cannot create the run folder: {exc.strerror or exc}") from None
    return path


def _load_all(items: Sequence[str], kind: str | None = None) -> list[Scenario]:
    scenarios = [load_scenario(find_scenario(item)) for item in items]
    names = [s.name for s in scenarios]
    for s in scenarios:
        if kind is not None and s.kind != kind:
            raise ScenarioError(f"{s.source}: kind: expected {kind!r} here, got {s.kind!r}")
        if names.count(s.name) > 1:
            raise ScenarioError(f"{s.source}: name: {s.name!r} given twice (it names the run folder)")
    return scenarios


# --- run ---------------------------------------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    from scenarios.progress import Progress
    from scenarios.runner import run_all
    items = list(args.files)
    if args.all:
        items += [str(p) for p in shipped_scenarios() if load_scenario(p).kind == "flight"]
    if not items:
        raise ScenarioError("run: name scenario files (or shipped names), or --all")
    scenarios = _load_all(items, "flight")
    if args.ulog and args.no_record:
        raise ScenarioError("run: --ulog is made from the recording; it cannot go with --no-record")
    out = _out_dir(args.out or _timestamp_dir())
    print(f"scenarios: {len(scenarios)} scenario(s) -> {out}", flush=True)
    if _cold_kernels(scenarios):
        print("scenarios: compiling the plant's and the app's kernels in the first flight (first run only; "
              "progress in its plant.log and app.log)", flush=True)
    t0 = time.monotonic()
    try:
        with _engine(args) as engine, Progress(len(scenarios), "flights") as progress:
            engine.check_controllers(s.controller for s in scenarios)
            results = run_all(scenarios, out, engine, record=not args.no_record, progress=progress.done)
    except KeyboardInterrupt:       # the workers are gone; their flights stop on their parent-death signal
        from scenarios.runner import reap_leftovers
        reap_leftovers(out)
        raise
    if args.ulog:
        from scenarios.flight import write_ulog
        for s in scenarios:
            print(f"scenarios: {s.name}: {write_ulog(s, out / s.name)}", flush=True)
    failed = [r for r in results if not r["passed"]]
    print(f"scenarios: {len(results) - len(failed)} of {len(results)} passed in {time.monotonic() - t0:.1f} s; "
          f"results in {out}", flush=True)
    for r in failed:
        names = ", ".join(c["name"] for c in r["criteria"] if not c["passed"])
        sys.stderr.write(f"scenarios: FAILED {r['scenario']}: {names}\n")
    return EXIT_FAILED if failed else EXIT_OK


def _cold_kernels(scenarios) -> bool:
    """Whether the plant's or the app's warm-up of these flights would compile: from the kernels those warm-ups
    used when they last ran here (`jit.warm`; never run: cold), not from every kernel of their modules, of which
    the in-process batch forms are never compiled by a flight (docs/performance.md)."""
    from offboard.controllers.registry import make_controller
    from offboard.flight.warm_up import SHARED_KERNEL_MODULES
    from sitl_plant.vehicle import jit
    from sitl_plant.vehicle.params import load_vehicle
    from sitl_plant.warm_up import KERNEL_MODULES
    apps = {(jit.module_of(make_controller(s.controller, load_vehicle(s.vehicle), s.gains)), *SHARED_KERNEL_MODULES)
            for s in scenarios}
    return not (jit.warm("the plant's", KERNEL_MODULES) and all(jit.warm("the app's", m) for m in apps))


@contextlib.contextmanager
def _engine(args: argparse.Namespace):
    """The execution engine the options name, its address printed; a cluster that does not answer is a usage
    error (EngineError, one line, exit 2)."""
    from scenarios.engine import Engine
    tls = None
    if args.tls_ca_file or args.tls_cert or args.tls_key:
        if not (args.tls_ca_file and args.tls_cert):
            raise EngineError("--tls-ca-file and --tls-cert go together (and --tls-key, unless the key is in the "
                              "certificate file)")
        if args.cluster is None and args.scheduler_file is None:
            raise EngineError("--tls-* are for an existing cluster (--cluster, --scheduler-file); the local one "
                              "makes its own certificates")
        tls = TlsFiles(args.tls_ca_file, args.tls_cert, args.tls_key)
    with Engine.open(args.jobs, cluster=args.cluster, scheduler_file=args.scheduler_file,
                     dashboard=args.dashboard, security=tls) as engine:
        dashboard = f"; dashboard {engine.dashboard}" if engine.dashboard else ""
        print(f"scenarios: engine: {engine.description}{dashboard}", flush=True)
        yield engine


def _add_engine_options(p: argparse.ArgumentParser, what: str) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=_positive_int, default=None,
                       help=f"{what} at a time on a local Dask cluster (default: one worker per core); "
                            "1: in this process, no cluster")
    where.add_argument("--cluster", metavar="ADDRESS", default=None,
                       help="an existing Dask scheduler, tls://host:8786 (or tcp://, unauthenticated: whoever "
                            "reaches it runs code on its workers; docs/scaling.md, docs/security.md)")
    where.add_argument("--scheduler-file", metavar="FILE", type=Path, default=None,
                       help="an existing Dask cluster's scheduler file (dask scheduler --scheduler-file)")
    p.add_argument("--tls-ca-file", metavar="FILE", type=Path, default=None,
                   help="an existing TLS cluster's CA certificate (PEM); without --tls-*, Dask's own configuration")
    p.add_argument("--tls-cert", metavar="FILE", type=Path, default=None, help="our client certificate (PEM)")
    p.add_argument("--tls-key", metavar="FILE", type=Path, default=None, help="its private key (PEM)")
    p.add_argument("--dashboard", action="store_true",
                   help="serve the local cluster's Dask dashboard (on loopback; off by default)")
    p.add_argument("--no-dashboard", action="store_true", help=argparse.SUPPRESS)   # the default now; kept


# --- sweep -------------------------------------------------------------------------------------------------------
def cmd_sweep(args: argparse.Namespace) -> int:
    from scenarios import report, sweep
    (base,) = _load_all([args.file or DEFAULT_SWEEP], "sweep")
    grid = sweep.grid_from_scenario(base, controllers=args.controllers, levels=args.levels,
                                    disturbance=args.disturbance, seeds=args.seeds, duration_s=args.duration)
    _check_grid(grid, base)
    out = _out_dir(args.out or _timestamp_dir() / base.name)
    n = len(grid.controllers) * len(grid.cases)
    # how each flight is flown (over MAVLink, or the closed loop simulated without it); where the batch runs is the
    # engine's line (a cluster): "(in-process)" here read as the engine's
    how = "over MAVLink" if args.mavlink else "closed loop simulated, no MAVLink"
    print(f"scenarios: sweep {base.name}: {n} flights of {grid.scenario.duration_s:g} s ({how}) -> {out}", flush=True)
    with _engine(args) as engine:
        engine.check_controllers(grid.controllers)
        rows, cells, wall = _sweep_on(engine, grid, out, args.mavlink)
    command = "scenarios " + " ".join(sys.argv[1:])
    written = report.write_sweep_outputs(grid, rows, cells, out, wall_s=wall, command=command, png=args.png,
                                         how="MAVLink" if args.mavlink else "in-process")
    for line in written:
        print(f"scenarios: {line}", flush=True)
    bar = grid.bar_window
    failed = sum(sweep.failed(r, bar) for r in rows)
    print(f"scenarios: sweep done in {wall:.1f} s; {failed} of {len(rows)} flights failed over {bar[0]:g}-{bar[1]:g} s "
          f"({sum(r['diverged'] for r in rows)} diverged; failed: diverged, ground, or above "
          f"{100 * sweep.FAILURE_RMS_M:g} cm RMS; counted in the tables)", flush=True)
    diverged = [r for r in rows if r["diverged"]]
    if base.criteria.diverged is False and diverged:
        cases = ", ".join(f"{r['controller']} {100 * r['level']:g} % {r['disturbance']} seed {r['seed']}"
                          for r in diverged[:5])
        sys.stderr.write(f"scenarios: FAILED {base.name}: diverged: {len(diverged)} of {len(rows)} vehicles "
                         f"({cases}{', ...' if len(diverged) > 5 else ''})\n")
        return EXIT_FAILED
    return EXIT_OK


def cmd_tune(args: argparse.Namespace) -> int:
    """`scenarios tune`: the study in this process, its trials' flights on the engine (docs/scaling.md)."""
    from offboard.sim.protocol import ProtocolError
    from scenarios import sweep, tune
    try:                                          # here first, before a cluster is started and warmed for it
        tune.check_args(args)
    except (tune.TuneError, ProtocolError) as exc:
        sys.stderr.write(f"scenarios: error: {exc}\n")
        return EXIT_USAGE
    with _engine(args) as engine:
        engine.check_controllers([args.controller])
        engine.warm(sweep.warm_kernels)
        return tune.cmd_tune(args, evaluate_many=tune.on_engine(engine))


def cmd_compare(args: argparse.Namespace) -> int:
    """`scenarios compare`: every row's flights on the engine, then the tables (and with --docs the docs)."""
    from scenarios import compare, compare_report
    from scenarios.progress import Progress
    try:
        grid = compare.grid_from_args(args)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    out = _out_dir(args.out or _timestamp_dir() / "compare")
    tasks = compare.chunks(grid)
    print(f"scenarios: compare: {len(grid.rows)} rows x {len(grid.cases)} flights under protocol {grid.protocol} "
          f"({len(tasks)} batches) -> {out}", flush=True)
    with _engine(args) as engine, Progress(len(tasks), "chunks") as progress:
        engine.check_controllers(r.controller for r in grid.rows)
        result = compare.run_comparison(grid, engine, progress.done, "scenarios " + " ".join(sys.argv[1:]))
    for line in compare_report.write_outputs(result, out) + (compare_report.write_docs(result) if args.docs else []):
        print(f"scenarios: {line}", flush=True)
    diverged = sum(c["diverged"] for c in result.cells)
    failures = sum(c["failures"] for c in result.cells)
    grounded = sum(f["grounded"] and not f["diverged"] for f in result.flights)
    print(f"scenarios: compare done in {result.wall_s:.1f} s; {failures} of {len(result.flights)} flights failed "
          f"({diverged} diverged, {grounded} never lifted off or struck the ground, "
          f"{failures - diverged - grounded} above 10 cm RMS; counted in the tables)", flush=True)
    return EXIT_OK


def _sweep_on(engine, grid, out: Path, mavlink: bool):
    """The sweep's rows and cells on `engine`, with a progress bar; sweep_vehicles.csv (or each flight's files)
    written as results arrive."""
    from scenarios import report, sweep
    from scenarios.progress import Progress
    if mavlink:
        from scenarios.runner import run_all
        with Progress(len(grid.controllers) * len(grid.cases), "flights") as progress:
            return sweep.run_sweep(grid, engine, mavlink_runner=lambda scenarios: run_all(
                scenarios, out / "flights", engine, record=False, progress=progress.done))
    with Progress(len(sweep.chunks(grid)), "chunks") as progress:
        def on_rows(rows, done, total):
            report.write_vehicle_rows(grid, rows, out)
            progress.done(f"[{done}/{total}] chunks: {len(rows)} vehicles done")
        return sweep.run_sweep(grid, engine, on_rows=on_rows)


def _check_grid(grid, base: Scenario) -> None:
    from offboard.controllers.registry import ControllerError, make_controller
    from sitl_plant.vehicle.params import load_vehicle
    for c in grid.controllers:
        try:
            make_controller(c, load_vehicle(base.vehicle))       # resolved and, a plugin, trial-called now
        except ControllerError as exc:
            raise ScenarioError(f"--controllers: {exc}") from None
    for lv in grid.levels:
        if not 0.0 <= lv < 1.0:
            raise ScenarioError(f"--levels: expected fractions in [0, 1), got {lv:g}")
    for d in grid.disturbance:
        if d not in ("off", "on"):
            raise ScenarioError(f"--disturbance: expected off and/or on, got {d!r}")
    if not grid.windows_s:
        raise ScenarioError(f"{base.source}: sweep.windows_s: none ends within the duration")


# --- list / check ------------------------------------------------------------------------------------------------
def cmd_list(args: argparse.Namespace) -> int:
    for path in shipped_scenarios():
        s = load_scenario(path)
        print(f"{s.name:<26} {s.kind:<6} {s.description}")
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    for s in _load_all(args.files):
        print(f"{s.source}: ok ({s.kind}, {s.name})")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="scenarios", description="Declarative scenario files: MAVLink runs and the paper's sweep.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="fly scenario files over MAVLink against sitl-plant")
    run.add_argument("files", nargs="*", metavar="FILE|NAME")
    run.add_argument("--all", action="store_true", help="every shipped flight scenario")
    run.add_argument("--out", type=Path, default=None, help="run folder (default runs/<timestamp>)")
    _add_engine_options(run, "flights")
    run.add_argument("--no-record", action="store_true", help="no rerun recording (flight.rrd)")
    run.add_argument("--ulog", action="store_true",
                     help="also flight.ulg in each run folder: the recording as a PX4 ULog (docs/ulog.md)")
    run.set_defaults(func=cmd_run)
    sw = sub.add_parser("sweep", help="the paper's comparison: controllers x uncertainty x disturbance x seeds")
    sw.add_argument("file", nargs="?", metavar="FILE|NAME",
                    help=f"a kind = \"sweep\" scenario, default {DEFAULT_SWEEP}")
    sw.add_argument("--controllers", type=_list(str), default=None, help="e.g. amrise,mrise,px4,se3")
    sw.add_argument("--levels", type=_list(float), default=None, help="uncertainty fractions, e.g. 0,0.05,0.1,0.15")
    sw.add_argument("--disturbance", type=_list(str), default=None, help="off,on")
    sw.add_argument("--seeds", type=_positive_int, default=None, help="seeds per cell")
    sw.add_argument("--duration", type=number_arg(0.0, MAX_DURATION_S), default=None, help="flight length [s]")
    sw.add_argument("--out", type=Path, default=None, help="output folder (default runs/<timestamp>/<name>)")
    _add_engine_options(sw, "batches (or MAVLink flights)")
    sw.add_argument("--mavlink", action="store_true", help="fly every case over MAVLink through the runner")
    sw.add_argument("--png", type=Path, default=None, help="also write the bar graph here (e.g. docs/img/...)")
    sw.set_defaults(func=cmd_sweep)
    from scenarios.tune import add_parser as add_tune_parser
    tune = add_tune_parser(sub, _positive_int)
    _add_engine_options(tune, "trials")
    tune.set_defaults(func=cmd_tune)
    from scenarios.compare import add_parser as add_compare_parser
    compare = add_compare_parser(sub, _positive_int, _list(float), _list(str))
    _add_engine_options(compare, "batches")
    compare.set_defaults(func=cmd_compare)
    ls = sub.add_parser("list", help="the shipped scenarios")
    ls.set_defaults(func=cmd_list)
    check = sub.add_parser("check", help="validate scenario files without running them")
    check.add_argument("files", nargs="+", metavar="FILE|NAME")
    check.set_defaults(func=cmd_check)
    return p


def _check_limits(args: argparse.Namespace) -> None:
    """The batch sizes and output files of a command, before anything runs (ScenarioError: one line naming the
    flag and its limit)."""
    import os
    cores = len(os.sched_getaffinity(0))
    limits = [("vehicles", "--vehicles", MAX_VEHICLES, "vehicles per cell"),
              ("seeds", "--seeds", MAX_SEEDS, "seeds per cell"),
              ("budget", "--budget", MAX_TRIALS, "trials"),
              ("batch", "--batch", MAX_BATCH, "trials at a time")]
    if getattr(args, "cluster", None) is None and getattr(args, "scheduler_file", None) is None:
        limits.append(("jobs", "--jobs", LOCAL_JOBS_PER_CORE * cores,
                       f"local workers ({LOCAL_JOBS_PER_CORE} per core, {cores} cores here)"))
    for dest, flag, limit, what in limits:
        value = getattr(args, dest, None)
        if isinstance(value, int) and value > limit:
            raise ScenarioError(f"{flag} {value}: at most {limit:,} {what}")
    for dest, flag in (("png", "--png"), ("out", "--out")):
        path = getattr(args, dest, None)
        if path is None or (dest == "out" and args.command != "tune"):   # run/sweep/compare --out: a folder
            continue
        try:
            check_output(path, flag, parents=True)
        except OutputFileError as exc:
            raise ScenarioError(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        _check_limits(args)
        return args.func(args)
    except (ScenarioError, EngineError) as exc:
        sys.stderr.write(f"scenarios: error: {exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("scenarios: interrupted: children stopped; finished scenarios are in the run folder\n")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
