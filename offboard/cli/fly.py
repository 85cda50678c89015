"""The MAVLink flight subcommands of `offboard`: `fly` (implied by `offboard --udp 14540 ...`) and `demo`.

`offboard.cli` owns the parser and registers `fly` with `add_fly_parser` (and `demo` with
`offboard.cli.demo.add_demo_parser`, which builds on the options here). Every bad value or
file ends as one line and exit status 2 before any socket opens; a flight ends with `offboard.flight.app`'s exit codes
(docs/offboard-app.md), the summary on stdout and, on failure, one `offboard: error: ...` line on stderr.

rerun is imported only when a flight records (`make_recorder`), after every option has been checked.
"""
from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from typing import TextIO

from mavlink_bridge import EndpointError, SigningKeyError, load_key, parse_endpoint
from mavlink_bridge.px4 import OFFBOARD_LOCAL_PORT, OFFBOARD_REMOTE_PORT
from offboard.controllers.registry import CONTROLLER_HELP, make_controller
from offboard.flight.app import fly
from offboard.flight.core.flight_types import CONNECT_TIMEOUT_S, FlightOutcome, FlightSetup
from offboard.flight.core.guard import GuardError, GuardLimits
from offboard.flight.core.setpoints import SetpointMode
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec, trajectory_duration
from sitl_plant.vehicle.params import DEFAULT_VEHICLE, load_vehicle
from sitl_plant.vehicle.recording_plan import RecordingError, RecordingPlan, check_log_path

DEFAULT_PEER_HOST = "127.0.0.1"      # --peer PORT: the vehicle on this host
DEFAULT_TRAJECTORY = "helix:z=2"     # the paper's helix lifted 2 m: it starts on the ground otherwise
MAX_RATE_HZ = 1000.0                 # the plant's physics step is 1 ms


# Errors a user can cause with flight options or files, beyond offboard.cli.USER_ERRORS; each is one line.
FLIGHT_USER_ERRORS = (SigningKeyError, EndpointError, RecordingError, GuardError)


def number_arg(low: float, high: float = math.inf, *, inf_off: bool = False):
    """An argparse type: a number in (low, high], finite unless `inf_off` (then inf means "off")."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number{' or inf' if inf_off else ''}, "
                                             f"got {text!r}") from None
        if inf_off and value == math.inf:
            return value
        if not (math.isfinite(value) and low < value <= high):
            where = f"> {low:g}" if high == math.inf else f"in ({low:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"must be {where}{' (inf: off)' if inf_off else ''}, got {text!r}")
        return value
    return parse


GUARD_LIMIT = number_arg(0.0, inf_off=True)    # a guard limit: a number > 0, or inf (off)


def _bind(text: str) -> str:
    """--udp PORT | HOST:PORT -> an udpin endpoint string."""
    try:
        spec = parse_endpoint(text if text.startswith("udp") else f"udpin:{text}")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if spec.mode != "bind":
        raise argparse.ArgumentTypeError(f"--udp binds; use --connect {text} to send to a server")
    return str(spec)


def _connect(text: str) -> str:
    """--connect udpout:HOST:PORT -> that endpoint string."""
    try:
        spec = parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if spec.mode != "connect":
        raise argparse.ArgumentTypeError(f"--connect needs udpout:HOST:PORT (to bind, use --udp), got {text!r}")
    return str(spec)


def _peer(text: str) -> str | None:
    """--peer HOST:PORT | PORT | any -> "HOST:PORT" (loopback for a bare port), or None for `any`."""
    if text.strip().lower() == "any":
        return None
    try:
        spec = parse_endpoint(f"udpout:{text}" if ":" in text else f"udpout:{DEFAULT_PEER_HOST}:{text}")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("udpout:", "")) from None
    return f"{spec.host}:{spec.port}"


def add_flight_options(p: argparse.ArgumentParser, *, duration: float | None = None) -> None:
    p.add_argument("--controller", default="amrise", metavar="NAME|MODULE:NAME", help=CONTROLLER_HELP)
    p.add_argument("--trajectory", default=DEFAULT_TRAJECTORY,
                   help=f"helix, hover, figure8 (with :key=value), minsnap:FILE, ulog:LOG.ulg[,key=value], default "
                        f"{DEFAULT_TRAJECTORY}")
    p.add_argument("--gains", default=None, metavar="FILE", help="gain file (default: the controller's own)")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE, metavar="FILE|NAME",
                   help="the controller's nominal parameters (shipped name or .toml)")
    p.add_argument("--duration", type=number_arg(0.0), default=duration, metavar="S",
                   help="trajectory phase [s] after the take-off (default 30, or the trajectory's length)")
    p.add_argument("--rate", type=number_arg(0.0, MAX_RATE_HZ), default=250.0, metavar="HZ",
                   help="control rate and requested telemetry rate [Hz], default 250 (lockstep: match the "
                        "plant's --lockstep-period)")
    p.add_argument("--mode", choices=[m.value for m in SetpointMode], default=SetpointMode.ACTUATOR.value,
                   help="actuator: SET_ACTUATOR_CONTROL_TARGET (PX4 <= 1.13, our plant); rates: "
                        "SET_ATTITUDE_TARGET body rates + thrust (PX4 >= 1.14)")
    p.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (32 bytes or hex)")
    p.add_argument("--log", default=None, metavar="FILE.rrd", help="write a rerun recording of the flight")
    p.add_argument("--spawn", action="store_true", help="stream the recording to a live rerun viewer")
    p.add_argument("--recording-id", default=None, metavar="ID",
                   help="the recording id (default: a new one); give the plant the same (docs/recording.md)")
    p.add_argument("--ulog", default=None, metavar="FILE.ulg",
                   help="also write the flight as a PX4 ULog, made from the recording after the landing (records "
                        "FILE.rrd beside it unless --log names one; docs/ulog.md)")
    p.add_argument("--log-rate", type=number_arg(0.0), default=None, metavar="HZ",
                   help="log one row per 1/HZ of simulated time instead of every control step")
    g = GuardLimits()
    p.add_argument("--guard-tilt-max", type=GUARD_LIMIT, default=g.tilt_max_deg, metavar="DEG",
                   help=f"divergence guard: land once the vehicle tilts beyond this [deg], default "
                        f"{g.tilt_max_deg:g} (inf: off)")
    p.add_argument("--guard-position-error-max", type=GUARD_LIMIT, default=g.position_error_max_m, metavar="M",
                   help=f"divergence guard: land once |p - p_d| exceeds this [m], default {g.position_error_max_m:g}")
    p.add_argument("--guard-lambda-growth-max", type=GUARD_LIMIT, default=g.lambda_growth_max, metavar="X",
                   help=f"divergence guard (adaptive MRISE): land once a lambda-hat exceeds X times its start "
                        f"value, default {g.lambda_growth_max:g}")


def add_fly_parser(sub) -> None:
    fly_p = sub.add_parser("fly", help="fly over MAVLink (implied: `offboard --udp 14540 ...`)")
    link = fly_p.add_mutually_exclusive_group()
    link.add_argument("--udp", type=_bind, default=None, metavar="[HOST:]PORT",
                      help=f"bind this UDP port and wait for the vehicle, as MAVSDK's udpin (default "
                           f"127.0.0.1:{OFFBOARD_REMOTE_PORT}: loopback only; 0.0.0.0:PORT listens on every "
                           f"interface)")
    link.add_argument("--connect", type=_connect, default=None, metavar="udpout:HOST:PORT",
                      help="talk first to a vehicle listening at HOST:PORT")
    fly_p.add_argument("--peer", type=_peer, default=f"{DEFAULT_PEER_HOST}:{OFFBOARD_LOCAL_PORT}",
                       metavar="[HOST:]PORT|any",
                       help=f"with --udp: the vehicle's address, the only sender taken (default "
                            f"{DEFAULT_PEER_HOST}:{OFFBOARD_LOCAL_PORT}, PX4 SITL's and sitl-plant's); any: the first "
                            f"sender of a whole MAVLink frame, as MAVSDK (docs/security.md)")
    fly_p.add_argument("--lockstep", action="store_true",
                       help="one control step per telemetry sample (docs/lockstep.md) instead of a fixed rate")
    fly_p.add_argument("--connect-timeout", type=number_arg(0.0), default=CONNECT_TIMEOUT_S, metavar="S",
                       help="wait this long for the vehicle's HEARTBEAT [s] (a cold sitl-plant compiles first)")
    add_flight_options(fly_p)
    fly_p.set_defaults(func=cmd_fly)


def flight_setup(args: argparse.Namespace, endpoint: str, lockstep: bool,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, peer: str | None = None) -> FlightSetup:
    """Load and check everything (ParamsError, GainsError, TrajectoryError, ... one line each); `peer`: the
    vehicle's "HOST:PORT" (FlightSetup.peer)."""
    nominal = load_vehicle(args.vehicle)
    controller = make_controller(args.controller, nominal, args.gains)
    trajectory = from_spec(args.trajectory)
    try:
        WithTakeoff(trajectory)      # refuses now, not in the air, a trajectory a take-off cannot reach
    except TrajectoryError as exc:
        raise TrajectoryError(f"--trajectory {args.trajectory}: {exc}") from None
    duration = trajectory_duration(trajectory, args.duration)
    key = load_key(args.signing_key) if args.signing_key else None
    guard = GuardLimits(tilt_max_deg=args.guard_tilt_max, position_error_max_m=args.guard_position_error_max,
                        lambda_growth_max=args.guard_lambda_growth_max)
    return FlightSetup(endpoint=endpoint, peer=peer, nominal=nominal, controller=controller,
                       trajectory=trajectory, duration_s=duration, rate_hz=args.rate, mode=SetpointMode(args.mode),
                       lockstep=lockstep, signing_key=key, connect_timeout_s=connect_timeout_s, guard=guard)


def recording_plan(args: argparse.Namespace) -> RecordingPlan | None:
    """The recording --log / --spawn ask for (RecordingError on a bad file name or rate), or None."""
    if getattr(args, "ulog", None) is not None:
        args.log = args.log or str(check_log_path(args.ulog, ".ulg", "--ulog").with_suffix(".rrd"))
    if args.log is None and not args.spawn:
        return None
    return RecordingPlan.make(args.log, recording_id=args.recording_id, rate_hz=args.log_rate)


def check_recording_space(plan: RecordingPlan | None, setup: FlightSetup) -> None:
    """RecordingError now, before any socket opens, if the recording of this flight will not fit on its disk."""
    if plan is not None and plan.log_path is not None:
        takeoff = WithTakeoff(setup.trajectory).takeoff_duration_s
        plan.check_space(setup.prestream_s + takeoff + setup.duration_s)


def make_recorder(plan: RecordingPlan | None, spawn: bool, setup: FlightSetup):
    """The rerun recorder of `plan` (`offboard.logs.recorder.FlightRecorder`), or None; rerun is imported only here."""
    if plan is None:
        return None
    from offboard.logs.recorder import FlightRecorder, sample_path
    return FlightRecorder(plan.log_path, spawn=spawn, recording_id=plan.recording_id, rate_hz=plan.rate_hz,
                          desired_path_enu=sample_path(setup.trajectory, setup.duration_s))


class Console:
    """Event lines on stdout, stamped with the wall time since the command started."""

    def __init__(self, out: TextIO = sys.stdout) -> None:
        self.out = out
        self.t0 = time.monotonic()

    def __call__(self, text: str) -> None:
        print(f"offboard: [{time.monotonic() - self.t0:6.2f} s] {text}", file=self.out, flush=True)


def _write_ulog(rrd, ulog: tuple[str, FlightSetup] | None) -> None:
    """The --ulog file from the merged recording `rrd` (offboard.logs.ulog.export), or one line saying why not."""
    if ulog is None or ulog[0] is None:
        return
    from offboard.logs.ulog.export import export_ulog
    try:
        print(f"offboard: {export_ulog(rrd, ulog[0], ulog[1].nominal, 1.0 / ulog[1].rate_hz)}")
    except (ValueError, OSError) as exc:
        print(f"offboard: ulog not written: {exc}")


def report_outcome(outcome: FlightOutcome, recorder, ulog: tuple[str, FlightSetup] | None = None) -> int:
    """Print the summary, close the recording (and write the ULog made from it), print the result line; the exit
    code."""
    for line in outcome.summary.lines():
        print(f"offboard: {line}")
    if recorder is not None:
        try:
            summary = recorder.close()
            print(f"offboard: {summary.line()}")
        except (ValueError, OSError) as exc:          # RecordingError is a ValueError
            print(f"offboard: recording not finished: {exc}")
        else:
            _write_ulog(summary.path, ulog)
    if outcome.code == 0:
        print(f"offboard: {outcome.reason}", flush=True)
    else:
        sys.stdout.flush()
        print(f"offboard: error: {outcome.reason} (exit {outcome.code})", file=sys.stderr, flush=True)
    return outcome.code


def cmd_fly(args: argparse.Namespace) -> int:
    endpoint = args.connect or args.udp or str(parse_endpoint(f"udpin:127.0.0.1:{OFFBOARD_REMOTE_PORT}"))
    plan = recording_plan(args)
    setup = flight_setup(args, endpoint, args.lockstep, args.connect_timeout, peer=args.peer)
    check_recording_space(plan, setup)
    recorder = make_recorder(plan, args.spawn, setup)
    outcome = asyncio.run(fly(setup, recorder, Console()))
    return report_outcome(outcome, recorder, (args.ulog, setup))
