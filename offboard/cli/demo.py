"""`offboard demo`: the paper's helix with adaptive MRISE against an `sitl-plant` subprocess, in one command.

The demo binds the app's port first, then starts `python -m sitl_plant` (in its own session, so a Ctrl-C in the
terminal reaches only the app, which lands the vehicle before the plant is stopped), flies the flight of
`offboard.flight.app` against it (lockstep by default: as fast as the two processes go; `--realtime` to watch it at
wall-clock speed), writes the rerun recording `flight.rrd` (`--log FILE.rrd` elsewhere, `--no-log` none) with the
plant's ground truth and the app's estimate, reference, command and controller signals on one timeline, prints the
summary and stops the plant cleanly: SIGINT, wait, then kill. The recording is closed only after the plant has
exited, so both of its parts (app and plant) are complete when they are merged.

Start-up: the options are checked, the app's port bound and the plant started first; the app imports rerun, opens
its part of the recording and loads its numba kernels (`offboard.flight.warm_up`) while the plant boots.

Ports default to PX4 SITL's (plant 14580 -> app 14540, ground station 18570 -> 14550); `0` picks a free port.
A taken port fails with one line naming it. In lockstep the two processes are pinned to one CPU by default
(`--cpu`): a strict request-response pair is about twice as fast on one vCPU as across two
(../shared/reference/performance-notes.md).
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from mavlink_bridge.px4 import GCS_LOCAL_PORT, GCS_REMOTE_PORT, OFFBOARD_LOCAL_PORT, OFFBOARD_REMOTE_PORT
from mavlink_bridge.transport import free_udp_ports
from offboard.cli.children import spawn_async
from offboard.cli.fly import (Console, add_flight_options, check_recording_space, flight_setup, make_recorder,
                              recording_plan, report_outcome)
from offboard.flight.app import fly, open_connection
from offboard.flight.core.flight_types import (CONNECT_TIMEOUT_S, EXIT_NO_VEHICLE, EXIT_USAGE, FlightOutcome,
                                               FlightSetup, LoopStats)
from offboard.flight.core.summary import FlightSummary
from offboard.flight.warm_up import kernel_modules, warm_up
from sitl_plant.vehicle import jit

DEMO_LOG = "flight.rrd"            # the recording the demo writes unless --log says otherwise or --no-log
PLANT_START_TIMEOUT_S = CONNECT_TIMEOUT_S   # its first HEARTBEAT; a fresh machine first compiles the kernels
PLANT_STOP_TIMEOUT_S = 5.0        # SIGINT, then this long for the plant to close its sockets, then SIGKILL
ORPHAN_EXIT_S = 60.0              # the plant exits by itself when the app has been gone this long, disarmed, landed
PLANT_EXIT_GRACE_S = 2.0          # after the plant died, how long the flight gets to notice on its own


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a UDP port, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a UDP port 0..65535 (0: pick a free one), got {text!r}")
    return value


def _cpu(text: str) -> str | int:
    if text in ("auto", "off"):
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, off or a CPU number, got {text!r}") from None


def add_demo_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--realtime", action="store_true", help="real-time plant and fixed-rate loop (watch it live)")
    p.add_argument("--app-port", type=_port, default=OFFBOARD_REMOTE_PORT, metavar="PORT",
                   help=f"the app's UDP port, default {OFFBOARD_REMOTE_PORT} (0: a free port)")
    p.add_argument("--plant-port", type=_port, default=OFFBOARD_LOCAL_PORT, metavar="PORT",
                   help=f"the plant's offboard port, default {OFFBOARD_LOCAL_PORT} (0: a free port)")
    p.add_argument("--gcs-port", type=_port, default=GCS_LOCAL_PORT, metavar="PORT",
                   help=f"the plant's ground-station port (sends to {GCS_REMOTE_PORT}), default {GCS_LOCAL_PORT} "
                        "(0: a free port)")
    p.add_argument("--gcs-control", action="store_true",
                   help="let the ground station at the plant's GCS remote port (14550) command the vehicle; by "
                        "default the demo's GCS link is read-only (telemetry), as nothing needs it")
    p.add_argument("--cpu", type=_cpu, default="auto", metavar="auto|off|N",
                   help="pin app and plant to one CPU: auto = the app's current CPU in lockstep only")
    p.add_argument("--no-log", action="store_true", help=f"do not write the recording ({DEMO_LOG} by default)")
    p.add_argument("--plant-arg", action="append", default=[], metavar="ARG",
                   help="extra sitl-plant argument (repeatable), e.g. --plant-arg=--uncertainty=0.1")


def plant_command(app_port: int, plant_port: int, gcs_port: int, lockstep: bool, extra: list[str],
                  gcs_control: bool = False) -> list[str]:
    argv = [sys.executable, "-m", "sitl_plant", "--port", str(plant_port), "--remote-port", str(app_port),
            "--gcs-port", str(gcs_port), "--exit-when-orphaned", f"{ORPHAN_EXIT_S:g}"]
    # The demo needs no ground station: its link gives telemetry only, unless --plant-arg=--open-gcs-link (or a
    # GCS of your own: --gcs-control) asks otherwise (issue 28: binding the GCS port must take nothing).
    gcs = [] if gcs_control or "--open-gcs-link" in extra else ["--gcs-read-only"]
    return argv + (["--lockstep"] if lockstep else []) + gcs + extra


def plant_options(args: argparse.Namespace, lockstep: bool) -> list[str]:
    """What the plant must share with the app: the vehicle (the plant's true one, before any --plant-arg
    uncertainty), the signing key, and in lockstep one period per control step."""
    out = ["--vehicle", args.vehicle]
    if args.signing_key:
        out += ["--signing-key", args.signing_key]
    if lockstep:
        out += ["--lockstep-period", repr(1.0 / args.rate)]
    return out


def _demo_cpu(choice: str | int, lockstep: bool) -> int | None:
    if choice == "off" or (choice == "auto" and not lockstep):
        return None
    if choice == "auto":
        return current_cpu()
    return int(choice)


def current_cpu() -> int:
    """The CPU this process runs on now (/proc/self/stat field 39), or the lowest it may run on."""
    try:
        return int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[36])
    except (OSError, IndexError, ValueError):
        return min(os.sched_getaffinity(0))


async def _relay(stream: asyncio.StreamReader, console: Console) -> None:
    """The plant's output lines, prefixed, on our stdout."""
    while line := await stream.readline():
        console(f"plant: {line.decode(errors='replace').rstrip()}")


async def _stop(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        async with asyncio.timeout(PLANT_STOP_TIMEOUT_S):
            await proc.wait()
    except TimeoutError:
        proc.kill()
        await proc.wait()


async def run_demo(setup: FlightSetup, plant_cmd: list[str], cpu: int | None, console: Callable[[str], None],
                   open_recorder: Callable[[], object] = lambda: None) -> tuple[FlightOutcome, object]:
    """Bind, start the plant, open the recording (`open_recorder()`, while the plant boots), fly, stop the plant;
    the flight's outcome (or why the plant did not fly) and the recorder, still open."""
    try:
        conn = await open_connection(setup)
    except OSError as exc:
        return FlightOutcome(EXIT_USAGE, f"{exc.strerror or exc}; --app-port 0 picks a free port",
                             FlightSummary(), LoopStats()), None
    if cpu is not None:
        plant_cmd = plant_cmd + ["--cpu", str(cpu)]
    proc = await spawn_async(plant_cmd, stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
                             stderr=asyncio.subprocess.STDOUT, start_new_session=True)
    try:
        # The plant's lines are relayed from its start, as they come (its compile progress on a cold cache: it used
        # to arrive all at once after the app's own warm-up, which held the event loop). The app's kernels now, in a
        # thread, in parallel with the plant's warm-up (fly's own then finds them loaded), and the pin only after
        # the spawn (which would pass the mask on) and the warm-ups: on a cold cache both processes compile, and
        # pinned to one CPU they did so in series (docs/performance.md "Cold start").
        relay = asyncio.create_task(_relay(proc.stdout, console))

        def app_warm_up() -> None:
            with jit.compiling("the app's", kernel_modules(setup)):
                warm_up(setup)
        await asyncio.to_thread(app_warm_up)
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})      # the plant pins itself after its own warm-up
        recorder = open_recorder()
        async with asyncio.TaskGroup() as tg:
            flight = tg.create_task(fly(setup, recorder, console, conn=conn))
            exited = tg.create_task(proc.wait())
            await asyncio.wait({flight, exited}, return_when=asyncio.FIRST_COMPLETED)
            if not flight.done():
                await asyncio.wait({flight}, timeout=PLANT_EXIT_GRACE_S)
            if not flight.done():
                flight.cancel()
            await _stop(proc)
            exited.cancel()
            try:
                async with asyncio.timeout(PLANT_STOP_TIMEOUT_S):
                    await relay                       # its last lines, up to the end of its output
            except TimeoutError:
                relay.cancel()
    finally:
        with contextlib.suppress(ProcessLookupError):
            await _stop(proc)
        if not relay.done():
            relay.cancel()
    if flight.cancelled():
        return FlightOutcome(EXIT_NO_VEHICLE, f"sitl-plant exited with status {proc.returncode} (its output is "
                                              f"above)", FlightSummary(), LoopStats()), recorder
    return flight.result(), recorder


def cmd_demo(args: argparse.Namespace) -> int:
    lockstep = not args.realtime
    args.log = None if args.no_log else (args.log or (None if args.ulog else DEMO_LOG))   # --ulog: beside it
    given = (args.app_port, args.plant_port, args.gcs_port)        # 0: a free port
    free = iter(free_udp_ports(given.count(0)))
    app_port, plant_port, gcs_port = (port or next(free) for port in given)
    plan = recording_plan(args)
    setup = flight_setup(args, f"udpin:127.0.0.1:{app_port}", lockstep, connect_timeout_s=PLANT_START_TIMEOUT_S,
                         peer=f"127.0.0.1:{plant_port}")
    check_recording_space(plan, setup)
    # --spawn: the viewer first, the plant streams to it; else the recorder (rerun's import) while the plant boots
    spawned = make_recorder(plan, True, setup) if args.spawn else None
    plan = spawned.plan if spawned is not None else plan
    extra = plant_options(args, lockstep) + list(args.plant_arg) + (plan.plant_args() if plan else [])
    outcome, recorder = asyncio.run(run_demo(
        setup, plant_command(app_port, plant_port, gcs_port, lockstep, extra, args.gcs_control),
        _demo_cpu(args.cpu, lockstep),
        Console(), lambda: spawned if spawned is not None else make_recorder(plan, False, setup)))
    return report_outcome(outcome, recorder, (args.ulog, setup))


def add_demo_parser(sub) -> None:
    demo = sub.add_parser("demo", help="the paper's helix with adaptive MRISE against an sitl-plant subprocess")
    add_demo_options(demo)
    add_flight_options(demo)                  # --duration: 30 s, or a logged path's own length
    demo.set_defaults(func=cmd_demo)
