"""The `offboard` command: one subparser and one small function per subcommand.

    offboard simulate --controller amrise --trajectory helix --duration 30 --vehicle os4 --uncertainty 0.1 \\
                      --seed 1 --disturbance paper --gains FILE --n 1 [--log sim.rrd] [--spawn]
    offboard --udp 14540 [flight options]          fly over MAVLink (the `fly` subcommand is implied)
    offboard demo [--realtime] [flight options]    the helix against an `sitl-plant` subprocess
    offboard scenario FILE|NAME...                 `scenarios run FILE|NAME...` (docs/scenarios.md)
    offboard import-ulog LOG.ulg [-o LOG.rrd]      a PX4 log as a recording in the default layout (docs/ulog.md)
    offboard export-ulog FLIGHT.rrd [-o F.ulg]     a flight's recording as a PX4 ULog (what --ulog writes)

Flight exit codes are `offboard.flight.app.EXIT_*` (docs/offboard-app.md); `simulate` exits 0 when every vehicle
flew and tracked, EXIT_DIVERGED (6) when one diverged, else EXIT_GROUND (7) when one started on the ground and never
lifted off or struck it, else EXIT_TRACKING (8) when one's position RMS in a window is above --max-rms (default
FAILURE_RMS_M, 10 cm: the failure threshold of `scenarios compare`), after its table and recording.

Every user error (bad file, field or value) ends as one line `offboard: error: ...` on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from offboard.cli.demo import add_demo_parser
from offboard.cli.fly import FLIGHT_USER_ERRORS, GUARD_LIMIT, add_fly_parser
from offboard.controllers.gains import GainsError
from offboard.controllers.metrics import FAILURE_RMS_M, MetricsError
from mavlink_bridge.files import OutputFileError
from offboard.controllers.registry import CONTROLLER_HELP, UnknownControllerError, controller_info, make_controller
from offboard.flight.core.flight_types import EXIT_DIVERGED, EXIT_GROUND, EXIT_INTERRUPTED, EXIT_TRACKING
from offboard.logs.ulog.reading import UlogError
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec, trajectory_duration
from sitl_plant.vehicle.params import DEFAULT_VEHICLE, ParamsError, load_vehicle
from sitl_plant.vehicle.recording_plan import check_log_path

# Errors a user can cause with arguments or files; each carries a one-line message (`simulate` adds SensorError).
# The in-process closed loop (offboard.sim.simulate, the plant's physics) is imported only by `simulate`: a flight
# against a real PX4 never loads it.
USER_ERRORS = (GainsError, ParamsError, TrajectoryError, MetricsError, UnknownControllerError,
               UlogError, OutputFileError)


class _Parser(argparse.ArgumentParser):
    """argparse with its errors reduced to one line (no usage block)."""

    def error(self, message: str):
        sys.stderr.write(f"offboard: error: {message}\n")
        sys.exit(2)


class UsageError(ValueError):
    """A command-line value that argparse accepted but that makes no sense."""


def _overrides(items: Sequence[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set: expected KEY=VALUE, got {item!r}")
        lowered = raw.strip().lower()
        if lowered in ("true", "false"):
            out[key] = lowered == "true"
            continue
        try:
            out[key] = float(raw)
        except ValueError:
            out[key] = raw
    return out


# Per-loop checks at the nominal lag that the full-loop linearisation (over the lag range, both loops coupled)
# replaces: when it passes, their violation is a note, not a warning that contradicts the verdict.
SUPERSEDED_BY_FULL_LOOP = ("position_lag", "attitude_lag")


def _say_gain_checks(gains, nominal, uncertainty: float, sensors, control_dt: float) -> str | None:
    """The gain checks of an MRISE gain set for this flight: Condition 2 and the per-loop checks
    (offboard.controllers.gain_checks) and the full loop linearised over the motor-lag range of the vehicles
    flown at this sensor model's delay (offboard.analysis.loop_stability), each violated one a warning on stderr
    now; returns the full-loop line for the run's summary when it passed (a failed one is the warning, said once)."""
    from offboard.analysis.loop_stability import check_loop
    from offboard.controllers.gain_checks import check_gains, violations
    level = uncertainty or 0.0
    findings = check_gains(gains, nominal, uncertainty=uncertainty or 0.1,
                           omega_dot_tau_s=sensors.omega_dot_tau_s if sensors.omega_dot == "filtered" else 0.0,
                           delay_s=control_dt * (sensors.delay_steps + 0.5))
    result = check_loop(gains, nominal, level=level, sensors=sensors, control_dt=control_dt)
    superseded = []
    for finding in violations(findings):
        if result.ok and finding.name in SUPERSEDED_BY_FULL_LOOP:
            superseded.append(finding.name)
        else:
            print(f"warning: gain check {finding.name}: {finding.message}", file=sys.stderr)
    if superseded:                            # the full loop is the verdict; say once what it overrules
        print(f"note: gain check {', '.join(superseded)}: per loop, at the nominal lag, the other loop left out; "
              f"overruled by the full loop, stable over the lag range (docs/control-law-choices.md section 6)",
              file=sys.stderr)
    if not result.ok:
        print(f"warning: gain check full_loop: {result.message()}", file=sys.stderr)
        return None
    return f"gain check full_loop: {result.message()}"


def _windows(duration: float, offset: float) -> tuple[tuple[float, float], ...]:
    """5-15 s and 15 s-end of a flight of `duration` [s] that starts at `offset` (control-law.md section 6)."""
    end = offset + duration
    if duration <= 0:
        raise UsageError(f"--duration: must be longer than the takeoff ({offset:.2f} s)")
    if duration > 15.0:
        return ((offset + 5.0, offset + 15.0), (offset + 15.0, end))
    return ((offset + min(5.0, duration / 2), end),)


def cmd_simulate(args: argparse.Namespace) -> int:
    from offboard.sim.inputs import disturbance_from_spec, true_vehicles
    from offboard.sim.sensors import SensorConfig
    from offboard.sim.simulate import KERNEL_MODULES as SIMULATE_KERNEL_MODULES, simulate
    from sitl_plant.vehicle import jit
    logging = args.log is not None or args.spawn
    if args.log is not None:
        check_log_path(args.log)              # now, not after the run
    nominal = load_vehicle(args.vehicle)
    controller = make_controller(args.controller, nominal, args.gains, **_overrides(args.set))
    trajectory = from_spec(args.trajectory)
    own_length = args.duration is None
    args.duration = trajectory_duration(trajectory, args.duration)
    protocol = None
    if args.protocol is not None:             # the same protocol objects as `scenarios compare` and `tune`
        from offboard.sim.protocol import get_protocol
        protocol = get_protocol(args.protocol)
        given = [o for o, v, d in (("--start", args.start, None), ("--omega-dot", args.omega_dot, None),
                                   ("--omega-dot-tau", args.omega_dot_tau, None)) if v is not d]
        if given:
            raise UsageError(f"{given[0]}: the protocol {protocol.name!r} sets it; give one or the other")
        args.start = protocol.start
    start = args.start or "on_trajectory"
    offset = 0.0
    if start == "ground":   # windows count from the end of the takeoff
        trajectory = WithTakeoff(trajectory)
        offset = trajectory.takeoff_duration_s
        if own_length:
            args.duration += offset          # the whole path after the take-off
    if protocol is not None:
        sensors = protocol.sensors
    else:
        sensors = SensorConfig(omega_dot=args.omega_dot or "filtered",
                               omega_dot_tau_s=0.005 if args.omega_dot_tau is None else args.omega_dot_tau)
    true = true_vehicles(nominal, args.uncertainty, args.n, args.seed)
    loop_check = None
    if args.controller in ("amrise", "mrise"):
        loop_check = _say_gain_checks(controller.gains, nominal, args.uncertainty, sensors, args.control_dt)
    disturbance = disturbance_from_spec(args.disturbance, protocol, offset)
    try:
        with jit.compiling("the simulation's", (jit.module_of(controller), *SIMULATE_KERNEL_MODULES)):
            result = simulate(controller, trajectory, true_params=true, duration_s=args.duration, n=args.n,
                              control_dt=args.control_dt, disturbance=disturbance, sensors=sensors, start=start,
                              seed=args.seed, record_every=1 if args.n == 1 or logging else 0,
                              signals_every=1 if logging else 0, windows=_windows(args.duration - offset, offset),
                              threads=args.threads)
    except Exception as exc:                  # noqa: BLE001 (a plugin's own error: named, as a flight would)
        if controller_info(args.controller).trusted:
            raise
        print(f"offboard: controller {controller.name} failed in the simulation: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return EXIT_DIVERGED
    if protocol is not None:
        print(f"protocol {protocol.name}: {protocol.description} (the disturbance's t0 and the windows count from "
              f"the end of the {offset:.2f} s take-off)")
    print(f"{controller.name} on {args.trajectory}, {args.vehicle}, n = {args.n}, uncertainty +-{args.uncertainty:g}, "
          f"seed {args.seed}, disturbance {args.disturbance}, start {start}")
    if loop_check:
        print(loop_check)
    print(result.table())
    if logging:                               # vehicle 0, with its own true parameters
        from offboard.sim.record import log_sim_result
        recording_id = log_sim_result(result, trajectory, true[0] if isinstance(true, list) else true,
                                      log_path=args.log, spawn=args.spawn, disturbance=disturbance, nominal=nominal)
        print(f"recording {recording_id}: {args.log or 'live viewer only'} (vehicle 0)")
    lost, grounded = int(result.diverged.sum()), int(result.grounded.sum())
    vehicles = f"{args.n} vehicle{'s' * (args.n > 1)}"
    if lost:                                  # the table says which and when; the exit status says it failed
        print(f"offboard: {lost} of {vehicles} diverged", file=sys.stderr)
        return EXIT_DIVERGED
    if grounded:                              # the app's outcome rule (offboard.flight.core.outcome)
        print(f"offboard: {grounded} of {vehicles} never lifted off or struck the ground", file=sys.stderr)
        return EXIT_GROUND
    import numpy as np
    worst = np.max([rows["pos_rms_m"] for label, rows in result.metrics.items() if label != "run"], axis=0)
    off = int((~(worst <= args.max_rms)).sum())          # a NaN RMS (a window never reached) did not track either
    if off:
        print(f"offboard: {off} of {vehicles} tracked worse than --max-rms {args.max_rms:g} m (position RMS, worst "
              f"window {np.nanmax(worst):.3g} m)", file=sys.stderr)
        return EXIT_TRACKING
    return 0


def cmd_import_ulog(args: argparse.Namespace) -> int:
    out = Path(args.output) if args.output else Path(args.log).with_suffix(".rrd")
    check_log_path(out, option="-o")
    from offboard.logs.ulog.importer import import_ulog
    print(import_ulog(args.log, out))
    return 0


def cmd_export_ulog(args: argparse.Namespace) -> int:
    out = Path(args.output) if args.output else Path(args.recording).with_suffix(".ulg")
    check_log_path(out, ".ulg", "--ulog")
    if not Path(args.recording).is_file():
        raise UsageError(f"{args.recording}: no such file")
    from offboard.logs.ulog.export import export_ulog
    print(export_ulog(args.recording, out, load_vehicle(args.vehicle), 1.0 / args.rate))
    return 0


def add_ulog_parsers(sub) -> None:
    imp = sub.add_parser("import-ulog", help="a PX4 log (.ulg) as a rerun recording in the default layout")
    imp.add_argument("log", metavar="LOG.ulg")
    imp.add_argument("-o", "--output", default=None, metavar="LOG.rrd", help="default: LOG.rrd beside the log")
    imp.set_defaults(func=cmd_import_ulog)
    exp = sub.add_parser("export-ulog", help="a flight's merged recording (.rrd) as a PX4 ULog")
    exp.add_argument("recording", metavar="FLIGHT.rrd")
    exp.add_argument("-o", "--output", default=None, metavar="FLIGHT.ulg", help="default: beside the recording")
    exp.add_argument("--vehicle", default=DEFAULT_VEHICLE, metavar="FILE|NAME",
                     help="the nominal parameters the flight's controller had (normalises thrust, torque, motors)")
    exp.add_argument("--rate", type=float, default=250.0, metavar="HZ", help="the flight's control rate")
    exp.set_defaults(func=cmd_export_ulog)


def build_parser(with_simulate: bool = True) -> argparse.ArgumentParser:
    """`with_simulate=False` leaves out `simulate`, whose options need the in-process closed loop's modules."""
    parser = _Parser(prog="offboard", description="Offboard control of the adaptive MRISE quadrotor law. "
                     "`offboard --udp 14540` (fly) listens on loopback (127.0.0.1) only, unless given HOST:PORT "
                     "(0.0.0.0:14540: every interface); see `offboard fly --help`.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    if with_simulate:
        _add_simulate_parser(sub)
    add_fly_parser(sub)
    add_demo_parser(sub)
    add_ulog_parsers(sub)
    sub.add_parser("scenario", help="run scenario files over MAVLink: the same as `scenarios run FILE|NAME...` "
                                    "(see `scenarios run --help`)", add_help=False)
    return parser


def _add_simulate_parser(sub) -> None:
    from offboard.sim.sensors import OMEGA_DOT_SOURCES
    from offboard.sim.simulate import STARTS
    sim = sub.add_parser("simulate", help="in-process closed loop with metrics (no MAVLink)")
    sim.add_argument("--controller", default="amrise", metavar="NAME|MODULE:NAME", help=CONTROLLER_HELP)
    sim.add_argument("--trajectory", default="helix", help="helix, hover, figure8 (with :key=value), minsnap:FILE, ulog:LOG.ulg[,key=value]")
    sim.add_argument("--duration", type=float, default=None,
                     help="[s] of simulated time (with --start ground, the take-off included); default 30, or the "
                          "trajectory's own length (ulog:, minsnap:) plus the take-off")
    sim.add_argument("--protocol", default=None, metavar="NAME",
                     help="fly under a named test protocol (offboard.sim.protocol: idealised, realistic, "
                          "realistic_ramp): "
                          "its sensor model, delay, start and disturbance onset, as `scenarios compare` and `tune`")
    sim.add_argument("--vehicle", default=DEFAULT_VEHICLE, help="shipped name (os4, luukkonen) or a .toml file")
    sim.add_argument("--uncertainty", type=float, default=0.0,
                     help="true = nominal x (1 + delta), delta ~ U[-u, u] per parameter (seeded)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--disturbance", default="none", help="none | paper[:AMPLITUDE_N[:T0_S]] (default 0.5 N, 15 s)")
    sim.add_argument("--gains", default=None, help="gain file (default: the controller's shipped file)")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one gain")
    sim.add_argument("--n", type=int, default=1, help="number of vehicles (one uncertainty sample each)")
    sim.add_argument("--threads", type=int, default=1, metavar="T",
                     help="run a batch (--n > 1, no --log) on T threads (the same metrics; not px4)")
    sim.add_argument("--start", choices=STARTS, default=None, help="default on_trajectory")
    sim.add_argument("--control-dt", type=float, default=2e-3, help="[s] (physics runs at 1 ms)")
    sim.add_argument("--omega-dot", choices=OMEGA_DOT_SOURCES, default=None,
                     help="angular acceleration: dirty derivative of the gyro (default), or the plant's exact value")
    sim.add_argument("--omega-dot-tau", type=float, default=None,
                     help="dirty-derivative time constant [s] (default 0.005)")
    sim.add_argument("--max-rms", type=GUARD_LIMIT, default=FAILURE_RMS_M, metavar="M",
                     help=f"[m] exit {EXIT_TRACKING} when a vehicle's position RMS in a window is above this (default "
                          f"{FAILURE_RMS_M:g}: the failure threshold of `scenarios compare`; inf: no threshold)")
    sim.add_argument("--log", default=None, metavar="FILE.rrd",
                     help="write a rerun recording of vehicle 0 (the entity paths of a MAVLink flight)")
    sim.add_argument("--spawn", action="store_true", help="show the recording in a live rerun viewer")
    sim.set_defaults(func=cmd_simulate)


SUBCOMMANDS = ("simulate", "fly", "demo", "import-ulog", "export-ulog")


def _scenarios_run(args: list[str]) -> int:
    """`offboard scenario ...` is `scenarios run ...`: the `scenarios` console entry, found by name so that the
    app never imports the package that sits on top of it (docs/architecture.md, Import rules)."""
    from importlib.metadata import entry_points
    found = entry_points(group="console_scripts", name="scenarios")
    if not found:
        sys.stderr.write("offboard: error: scenario: the `scenarios` command is not installed "
                         "(pip install -e .)\n")
        return 2
    return next(iter(found)).load()(["run", *args])


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["scenario"]:
        return _scenarios_run(argv[1:])
    if not argv or argv[0] not in (*SUBCOMMANDS, "-h", "--help"):
        argv.insert(0, "fly")        # `offboard --udp 14540 ...` flies without naming the subcommand
    simulating = argv[0] in ("simulate", "-h", "--help")
    errors = (*USER_ERRORS, *FLIGHT_USER_ERRORS, UsageError)
    if simulating:
        from offboard.sim.protocol import ProtocolError
        from offboard.sim.sensors import SensorError
        errors = (*errors, SensorError, ProtocolError)
    try:
        args = build_parser(with_simulate=simulating).parse_args(argv)
        return args.func(args)
    except errors as exc:
        sys.stderr.write(f"offboard: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("offboard: interrupted before the flight started\n")
        return EXIT_INTERRUPTED


def run() -> NoReturn:
    """`main()` as a process: exit without the interpreter's teardown. Once main() returns the flight's files are
    closed and merged and its output is written; tearing down numba, rerun and numpy then still takes 0.5 s
    (measured), which a user (or a supervisor waiting for the app to stop after losing the vehicle) would wait for."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
