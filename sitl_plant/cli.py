"""The `sitl-plant` command: with no arguments, the default vehicle (os4) on the ground, disarmed, in Hold, in real
time on PX4 SITL's ports (offboard 14580 -> 14540, ground station 18570 -> 14550, loopback only).

`--hover SECONDS` instead integrates the physics model in-process at the analytic hover speed (no MAVLink).
`--log FILE.rrd` / `--connect URL` record the ground truth (the plant's part of a flight's rerun recording,
docs/recording.md); rerun is imported only then.
Errors in files, flags or ports are one line on stderr and exit status 2; SIGINT / SIGTERM stop the server
cleanly (sockets closed, exit status 0).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
from typing import NoReturn, TextIO

import numpy as np

from mavlink_bridge.signing import SigningKeyError
from sitl_plant.config import FAILSAFE_ACTIONS, ConfigError, PlantConfig, check, load_config
from sitl_plant.model import IDX_P, IDX_Q, IDX_U, IDX_V, Plant, hover_state
from sitl_plant.params_protocol import INT32, PARAM_SPECS, ParamError
from sitl_plant.process import run_process
from sitl_plant.vehicle.params import ParamsError, VehicleParams
from sitl_plant.vehicle.recording_plan import RecordingError, RecordingPlan, writable_file
from sitl_plant.vehicle.rotations import euler_from_quat

PROG = "sitl-plant"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        """One line on stderr and exit status 2 (argparse prints the usage too)."""
        self.exit(2, f"{PROG}: error: {message}\n")


def _number(positive: bool, integer: bool = False):
    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}, "
                                             f"got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            raise argparse.ArgumentTypeError(f"must be {'> 0' if positive else '>= 0'}, got {text!r}")
        return value
    return parse


def _port(text: str) -> int:
    value = _number(True, integer=True)(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"must be a UDP port 1..65535, got {text!r}")
    return value


def _parser() -> _Parser:
    p = _Parser(prog=PROG, description=(
        "The uncertain quadrotor behind a PX4-like MAVLink interface. With no arguments: vehicle os4 on the "
        "ground, disarmed, in Hold, real time, sysid 1 / compid 1, offboard link udp 14580 -> 127.0.0.1:14540 "
        "and ground-station link udp 18570 -> 127.0.0.1:14550. It listens on loopback (127.0.0.1) only unless "
        "--bind says otherwise. Flags override the --config file."))
    p.add_argument("--config", metavar="FILE", help="plant configuration (TOML; see docs/sitl-plant.md)")
    p.add_argument("--vehicle", metavar="NAME|FILE", help="shipped vehicle name or parameter file, default os4")
    p.add_argument("--seed", type=_number(False, integer=True), help="master seed (uncertainty, sensors, link)")
    p.add_argument("--uncertainty", type=float, metavar="LEVEL",
                   help="sample every parameter uniformly within +-LEVEL (a fraction, e.g. 0.1) with the seed")
    p.add_argument("--lockstep", action="store_true", help="lockstep clock (docs/lockstep.md)")
    p.add_argument("--lockstep-period", type=_number(True), metavar="S", help="simulated s per setpoint, 0.004")
    p.add_argument("--lockstep-timeout", type=_number(True), metavar="S",
                   help="wall s without setpoints before running in real time, 0.5")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 raw bytes or 64 hex digits)")
    p.add_argument("--bind", metavar="HOST", help="address to listen on, default 127.0.0.1 (0.0.0.0: all)")
    p.add_argument("--remote-host", metavar="HOST", help="where to send before a partner talks, 127.0.0.1")
    p.add_argument("--port", type=_port, help="offboard link local port, 14580")
    p.add_argument("--remote-port", type=_port, help="offboard link remote port, 14540")
    p.add_argument("--gcs-port", type=_port, help="ground-station link local port, 18570")
    p.add_argument("--gcs-remote-port", type=_port, help="ground-station link remote port, 14550")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--open-gcs-link", action="store_true",
                   help="take setpoints, arming, modes and PARAM_SET on the ground-station link from any sender, "
                        "not only from --gcs-remote-port (docs/security.md)")
    p.add_argument("--gcs-read-only", action="store_true",
                   help="no setpoints, arming, modes or PARAM_SET on the ground-station link from anyone: telemetry "
                        "and parameter reads only (what `offboard demo` and `scenarios run` use)")
    p.add_argument("--latch-first", action="store_true",
                   help="PX4's rule on the offboard link: the first sender owns it (default: only the app at "
                        "--remote-host:--remote-port; docs/security.md)")
    p.add_argument("--failsafe", choices=sorted(FAILSAFE_ACTIONS), help="offboard-loss action, default land")
    p.add_argument("--failsafe-hold-delay", type=_number(False), metavar="S",
                   help="hold this long before the failsafe action (COM_FAIL_ACT_T), default 0")
    p.add_argument("--cpu", type=_number(False, integer=True), metavar="N",
                   help="pin the process to CPU N (after its warm-up)")
    p.add_argument("--rt-priority", type=_number(True, integer=True), metavar="P",
                   help="run under SCHED_FIFO priority P (1-99, needs CAP_SYS_NICE): steadier real-time ticks on a "
                        "busy machine")
    p.add_argument("--stats", metavar="FILE", help="write link and server statistics (JSON) here on exit, "
                                                   "replacing FILE (written beside it, then renamed)")
    p.add_argument("--exit-when-orphaned", type=_number(True), metavar="SECONDS",
                   help="for runners: exit when nothing has come in on the offboard link for SECONDS (from the "
                        "start if no client came) while disarmed on the ground")
    p.add_argument("--list-params", action="store_true", help="print the PX4 parameters the plant has and exit")
    p.add_argument("--hover", type=_number(True), metavar="SECONDS",
                   help="no server: hold the analytic hover motor speed for SECONDS from 1 m up, in-process, "
                        "print the state every second and the final drift")
    p.add_argument("--dt", type=_number(True), metavar="S", help="RK4 step [s], default 0.001")
    rec = p.add_argument_group("recording (rerun, docs/recording.md)")
    rec.add_argument("--log", metavar="FILE.rrd", help="write the plant's part of the flight's recording here; an "
                                                       "existing FILE is replaced at exit, and only if the plant "
                                                       "served (written beside it until then)")
    rec.add_argument("--recording-id", metavar="ID", help="the flight's recording id, shared with the app "
                                                          "(default: a new one)")
    rec.add_argument("--connect", metavar="URL", help="stream the recording to a viewer, e.g. "
                                                      "rerun+http://127.0.0.1:9876/proxy")
    rec.add_argument("--log-rate", type=_number(True), metavar="HZ",
                     help="rows per second of simulated time, default 250")
    return p


def _with_flags(config: PlantConfig, args: argparse.Namespace) -> PlantConfig:
    """The configuration with the command-line flags on top, checked again."""
    r = dataclasses.replace
    top = {k: v for k, v in (("vehicle", args.vehicle), ("seed", args.seed), ("cpu", args.cpu),
                             ("rt_priority", args.rt_priority)) if v is not None}
    config = r(config, source="command line", **top)
    if args.uncertainty is not None:
        config = r(config, uncertainty=r(config.uncertainty, level=args.uncertainty))
    lock = {k: v for k, v in (("period_s", args.lockstep_period), ("timeout_s", args.lockstep_timeout)) if v}
    config = r(config, lockstep=r(config.lockstep, enabled=config.lockstep.enabled or args.lockstep, **lock))
    mav = {k: v for k, v in (("bind_host", args.bind), ("remote_host", args.remote_host),
                             ("offboard_port", args.port), ("offboard_remote_port", args.remote_port),
                             ("gcs_port", args.gcs_port), ("gcs_remote_port", args.gcs_remote_port),
                             ("signing_key", args.signing_key)) if v is not None}
    if args.open_gcs_link:
        mav["open_gcs_link"] = True
    if args.gcs_read_only:
        mav["gcs_read_only"] = True
    if args.latch_first:
        mav["offboard_latch_first"] = True
    if args.no_gcs:
        mav["gcs"] = False
    config = r(config, mavlink=r(config.mavlink, **mav))
    fs = {k: v for k, v in (("action", args.failsafe), ("hold_delay_s", args.failsafe_hold_delay)) if v is not None}
    config = r(config, failsafe=r(config.failsafe, **fs))
    if args.dt is not None:
        config = r(config, physics=r(config.physics, dt_s=args.dt))
    check(config)
    return config


# --- --hover: the physics alone ------------------------------------------------------------------------------------
def _state_line(plant: Plant) -> str:
    x = plant.x[0]
    rpy = np.degrees(euler_from_quat(x[IDX_Q]))
    fmt = lambda v: "[" + ", ".join(f"{c:+.6f}" for c in v) + "]"  # noqa: E731
    return (f"t={plant.t:8.3f} s  p_enu={fmt(x[IDX_P])} m  v_enu={fmt(x[IDX_V])} m/s  "
            f"rpy={fmt(rpy)} deg  u=[{', '.join(f'{c:.2f}' for c in x[IDX_U])}] rad/s")


def run_hover(params: VehicleParams, seconds: float, dt: float, out: TextIO) -> float:
    """Hold the hover speed for `seconds`, printing the state each second; return the position drift [m]."""
    plant = Plant(params, dt=dt, x0=hover_state(params))
    p0 = plant.x[0, IDX_P].copy()
    u = np.full(4, params.hover_motor_speed_rad_s)
    total = max(1, round(seconds / dt))
    per_second = max(1, round(1.0 / dt))
    print(_state_line(plant), file=out)
    done = 0
    while done < total:
        n = min(per_second, total - done)
        plant.step(u, n)
        done += n
        print(_state_line(plant), file=out)
    drift = float(np.linalg.norm(plant.x[0, IDX_P] - p0))
    print(f"drift: {drift:.3e} m after {plant.t:.3f} s at hover speed {u[0]:.2f} rad/s ({params.name}, "
          f"dt={dt:g} s)", file=out)
    return drift


def check_stats_path(path: str) -> str:
    """--stats: a file we can create in an existing, writable directory (checked before the sockets open)."""
    writable_file(path, "--stats", ConfigError)
    return path


def _list_params(out: TextIO) -> None:
    for spec in PARAM_SPECS.values():
        kind = "int32" if spec.kind == INT32 else "float"
        extra = " (read-only)" if spec.read_only else ""
        choices = f" one of {list(spec.choices)}" if spec.choices else f" [{spec.minimum:g}, {spec.maximum:g}]"
        print(f"{spec.name:17s} {kind:5s} default {spec.default:g}{choices}{extra}", file=out)


def _print_quietly(write) -> int:
    """`write(sys.stdout)`; a reader that closed the pipe early (`| head`) is not an error."""
    try:
        write(sys.stdout)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # the interpreter's final flush is quiet
    return 0


def open_recorder(args: argparse.Namespace, config: PlantConfig):
    """The plant's recorder for --log / --connect (RecordingError), or None; rerun is imported only then."""
    if args.log is None and args.connect is None:
        return None
    plan = RecordingPlan.make(args.log, recording_id=args.recording_id, rate_hz=args.log_rate,
                              connect_url=args.connect)
    from sitl_plant.recording import DEFAULT_PLANT_RATE_HZ, PlantRecorder
    return PlantRecorder.open(plan.log_path, plan.recording_id, config.true_params(), connect_url=plan.connect_url,
                              rate_hz=plan.rate_hz or DEFAULT_PLANT_RATE_HZ, nominal=config.nominal_params())


def main(argv: list[str] | None = None) -> int:
    # SIGTERM and SIGHUP behave like Ctrl-C until the server's own handlers are installed, so they always exit
    # cleanly (recording finalised, statistics written).
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.default_int_handler)
    args = _parser().parse_args(argv)
    try:
        if args.list_params:
            return _print_quietly(_list_params)
        if args.stats is not None:
            check_stats_path(args.stats)
        config = load_config(args.config) if args.config else PlantConfig()
        config = _with_flags(config, args)
        if args.hover is not None:
            run_hover(config.nominal_params(), args.hover, config.physics.dt_s, sys.stdout)
            return 0
        config.true_params()                       # fail here, before the sockets, on a bad vehicle
        recorder = open_recorder(args, config)     # before run() pins the process to its CPU
        served = False                             # an existing --log file is replaced only if the plant served
        try:
            orphaned = run_process(config, hooks=() if recorder is None else (recorder,),
                                   banner=lambda line: print(line, file=sys.stderr, flush=True),
                                   stats_path=args.stats, exit_when_orphaned_s=args.exit_when_orphaned)
            served = True
            if orphaned:
                print(f"{PROG}: {orphaned}", file=sys.stderr)
        finally:
            if recorder is not None:
                recorder.close(keep=served)
    except (ConfigError, ParamsError, ParamError, SigningKeyError, RecordingError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0
