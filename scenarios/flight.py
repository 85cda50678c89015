"""One MAVLink flight of a scenario, in its own process: `python -m scenarios.flight FILE --port P --out DIR`.

The runner (scenarios.runner) starts this process, then the plant. This process binds the app's UDP port,
flies the scenario with the offboard app's Python API (`offboard.flight.app.fly`) and writes `flight.json` in the run
folder. It talks to the runner in JSON lines on stdout, one object each:

    {"ready": {"plant_args": [...]}}    the port is bound; start the plant with these extra arguments
    {"done": {"outcome": ...}}          flight.json is written
    {"recording": "..."}                after the runner wrote "plant-stopped" on stdin: the .rrd is merged
    {"error": "..."}                    a one-line problem (exit status 2 for a bad file, 3 for a taken port)

The app's logging hook is `Observer`: tracking metrics per criterion window and the divergence flag (the app's own
streaming metrics, `offboard.flight.core.summary.TrackLog`, on the telemetry estimate, in trajectory time), the injected
fault, and the rerun recorder behind it; `fly` loads its numba kernels itself before connecting
(`offboard.flight.warm_up`), so the plant is started while it does. The fault `stop_setpoints_at_s` models a
companion computer that hangs: from that trajectory time nothing more leaves the app (no setpoint, heartbeat or
command), the flight task is cancelled, and what the vehicle does next (failsafe, landing) is for the runner's
ground-station monitor to see.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from offboard.controllers.base import Controller
from offboard.controllers.registry import make_controller
from offboard.flight.app import fly, open_connection
from offboard.flight.core.flight_types import Cause, FlightOutcome, FlightSetup
from offboard.flight.core.setpoints import SetpointMode
from offboard.flight.core.summary import TrackLog
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec
from scenarios.files import write_json
from scenarios.schema import Scenario, ScenarioError, load_scenario, scenario_from_resolved
from scenarios.tasks import race
from sitl_plant.vehicle.recording_plan import RecordingError, RecordingPlan

PRESTREAM_S = 1.0            # FlightSetup.prestream_s: setpoints streamed before OFFBOARD is asked for
# The plant starts with the flight's warm-up and, on a cold numba cache, compiles longer than it (docs/performance.md)
CONNECT_TIMEOUT_S = 120.0
MAX_EVENTS = 200             # event lines kept in flight.json


@dataclass(frozen=True)
class FlightPlan:
    """Where the plant starts and when the trajectory starts, as the app will compute it."""

    start_position_enu: tuple[float, float, float]   # on the ground below the trajectory's start
    start_yaw_rad: float
    takeoff_s: float           # WithTakeoff from there: trajectory time 0 is this long after the arming
    trajectory_start_s: float  # plant time at trajectory time 0 (pre-stream + take-off; a few ms of kicks more)


def flight_plan(scenario: Scenario) -> FlightPlan:
    ref = from_spec(scenario.trajectory).sample(0.0)
    start = (float(ref.p_enu[0]), float(ref.p_enu[1]), 0.0)
    takeoff = WithTakeoff(from_spec(scenario.trajectory), start_position_enu=start, start_yaw=ref.yaw)
    # plant time at trajectory time 0: the first (kick) setpoint advances one period, then pre-stream, take-off
    kick = 1.0 / scenario.rate_hz if scenario.clock == "lockstep" else 0.0
    takeoff_s = takeoff.takeoff_duration_s
    return FlightPlan(start, float(ref.yaw), takeoff_s, kick + PRESTREAM_S + takeoff_s)


class SilenceableConnection:
    """The app's MavConnection with a switch: after `silence()` nothing is sent (the companion computer hangs)."""

    def __init__(self, conn) -> None:
        self._conn = conn
        self.silent = False

    def silence(self) -> None:
        self.silent = True

    def send(self, msg) -> bool:
        return False if self.silent else self._conn.send(msg)

    def send_many(self, msgs) -> bool:
        return False if self.silent else self._conn.send_many(msgs)

    def __getattr__(self, name: str):
        return getattr(self._conn, name)


class Observer:
    """The app's FlightHook for a scenario: windowed metrics, divergence, the fault, the recorder."""

    def __init__(self, scenario: Scenario, plan: FlightPlan, recorder=None, silence=None) -> None:
        dt, self.takeoff_s = 1.0 / scenario.rate_hz, plan.takeoff_s
        self.windows = sorted({c.window_s for c in scenario.criteria.errors} | {(0.0, scenario.duration_s)})
        # TrackLog counts in control time (0 = the controller takes over); windows are in trajectory time
        self.log = TrackLog([(a + self.takeoff_s, b + self.takeoff_s) for a, b in self.windows], dt)
        self.recorder = recorder
        self.silence = silence
        self.stop_at_s = scenario.stop_setpoints_at_s
        self.stopped = asyncio.Event()
        self.stopped_at_s: float | None = None
        self.t0_plant_s: float | None = None       # plant time of the first control step
        self.last_tc = 0.0
        self.events: list[str] = []
        self.statustexts: list[str] = []

    # --- FlightHook ----------------------------------------------------------------------------------------------
    def on_tick(self, t: float, est, ref, cmd, controller, link_stats) -> None:
        if self.stopped_at_s is not None:
            return
        if self.t0_plant_s is None:
            self.t0_plant_s = t
        tc = t - self.t0_plant_s
        self.last_tc = tc
        self.log.record(tc, est, ref, cmd)
        if self.recorder is not None:
            self.recorder.on_tick(t, est, ref, cmd, controller, link_stats)
        if self.stop_at_s is not None and tc - self.takeoff_s >= self.stop_at_s:
            self.stopped_at_s = tc - self.takeoff_s
            self.silence()
            self.stopped.set()

    def on_event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        if self.recorder is not None:
            self.recorder.on_event(text, level, t)

    def on_statustext(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        self.statustexts.append(text)
        if self.recorder is not None:
            self.recorder.on_statustext(text, level, t)

    def flush(self) -> None:
        if self.recorder is not None:
            self.recorder.flush()

    def report(self, text: str) -> None:
        """The app's event lines (its console), stamped with the trajectory time of the last step."""
        if len(self.events) < MAX_EVENTS:
            self.events.append(f"[{self.last_tc - self.takeoff_s:8.3f} s] {text}")

    # --- the record ----------------------------------------------------------------------------------------------
    def record(self, outcome: FlightOutcome | None, scenario: Scenario, plan: FlightPlan, wall_s: float,
               controller: Controller) -> dict:
        windows = [{"window_s": list(w), "metrics": self.log.metrics(i)} for i, w in enumerate(self.windows)]
        diverged_at = self.log.diverged_at_s
        diverged_at = None if diverged_at is None else diverged_at - self.takeoff_s   # trajectory time
        if outcome is None:
            name, code, reason, summary, loop = ("stream_stopped", None,
                                                 f"setpoints stopped at t = {self.stopped_at_s:.3f} s (fault)",
                                                 None, None)
        else:
            name, code, reason = Cause(outcome.code).name.lower(), outcome.code, outcome.reason
            summary, loop = asdict(outcome.summary), _loop_stats(outcome)
        start = None if self.t0_plant_s is None else self.t0_plant_s + self.takeoff_s
        flown = {"name": controller.name, "gains_file": scenario.gains, "gains": controller.gain_values()}
        return {"scenario": scenario.name, "outcome": name, "code": code, "reason": reason, "controller": flown,
                "takeoff_s": plan.takeoff_s, "trajectory_start_plant_s": start,
                "trajectory_start_planned_s": plan.trajectory_start_s, "flown_s": self.last_tc - self.takeoff_s,
                "windows": windows, "diverged": diverged_at is not None, "diverged_at_s": diverged_at,
                "stopped_at_s": self.stopped_at_s, "summary": summary, "loop": loop, "events": self.events,
                "statustexts": self.statustexts[-MAX_EVENTS:], "wall_s": wall_s}


def _loop_stats(outcome: FlightOutcome) -> dict:
    loop = outcome.loop
    rtt = np.asarray(loop.rtt_s)
    return {"steps": loop.steps, "deadline_misses": loop.deadline_misses, "stale_steps": loop.stale_steps,
            "long_gaps": loop.long_gaps,
            "rtt_median_s": float(np.median(rtt)) if rtt.size else None,
            "rtt_p99_s": float(np.percentile(rtt, 99)) if rtt.size else None}


# --- the process ---------------------------------------------------------------------------------------------------
def flight_setup(scenario: Scenario, port: int, peer_port: int | None = None) -> FlightSetup:
    """`port`: the app's; `peer_port`: the plant's offboard port, the only sender taken (None: the first)."""
    nominal = scenario.nominal_params()
    controller = make_controller(scenario.controller, nominal, scenario.gains, **scenario.gain_overrides)
    peer = None if peer_port is None else f"127.0.0.1:{peer_port}"
    return FlightSetup(endpoint=f"udpin:127.0.0.1:{port}", peer=peer, nominal=nominal, controller=controller,
                       trajectory=from_spec(scenario.trajectory), duration_s=scenario.duration_s,
                       rate_hz=scenario.rate_hz, mode=SetpointMode(scenario.setpoint_mode),
                       lockstep=scenario.clock == "lockstep", connect_timeout_s=CONNECT_TIMEOUT_S,
                       prestream_s=PRESTREAM_S)


def emit(kind: str, value) -> None:
    print(json.dumps({kind: value}), flush=True)


async def fly_scenario(scenario: Scenario, plan: FlightPlan, port: int, out: Path,
                       recording: RecordingPlan | None, peer_port: int | None = None) -> tuple[dict, object]:
    """Fly and write flight.json; the record and the recorder (still open). The runner starts the plant on the
    "ready" line, before rerun is imported and the recorder opened, so the two overlap the plant's start-up."""
    setup = flight_setup(scenario, port, peer_port)
    try:
        conn = await open_connection(setup)
    except OSError as exc:
        raise ConnectionError(f"udp port {port}: {exc.strerror or exc}") from None
    emit("ready", {"plant_args": recording.plant_args() if recording is not None else []})
    recorder = _recorder(scenario, recording)
    tap = SilenceableConnection(conn)
    observer = Observer(scenario, plan, recorder, tap.silence)
    t_wall = time.monotonic()
    # The fault (stop_setpoints_at_s) ends the flight: the app goes silent now; fly(), cancelled by the race,
    # closes the connection on its way out.
    first, result = await race(fly(setup, observer, observer.report, conn=tap), observer.stopped.wait())
    outcome = result if first == 0 else None
    record = observer.record(outcome, scenario, plan, time.monotonic() - t_wall, setup.controller)
    write_json(out / "flight.json", record)
    return record, recorder


def _recorder(scenario: Scenario, recording: RecordingPlan | None):
    if recording is None:
        return None
    from offboard.logs.recorder import FlightRecorder, sample_path
    return FlightRecorder(recording.log_path, recording_id=recording.recording_id,
                          desired_path_enu=sample_path(from_spec(scenario.trajectory), scenario.duration_s))


def write_ulog(scenario: Scenario, run_dir: Path) -> str:
    """flight.ulg from the run's merged flight.rrd (offboard.logs.ulog.export); what was written, or why not."""
    from offboard.logs.ulog.export import export_ulog
    if not (run_dir / "flight.rrd").is_file():
        return "no flight.ulg: the run has no flight.rrd (--no-record, or the flight did not start)"
    try:
        return export_ulog(run_dir / "flight.rrd", run_dir / "flight.ulg", scenario.nominal_params(),
                           1.0 / scenario.rate_hz)
    except (ValueError, OSError) as exc:      # RecordingError: a recording without control steps
        return f"no flight.ulg: {exc}"


def _load(path: Path) -> Scenario:
    """A scenario file (.toml), or the resolved scenario the runner wrote (scenario.json)."""
    if path.suffix == ".json":
        return scenario_from_resolved(json.loads(path.read_text()))
    return load_scenario(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scenarios.flight", description=__doc__.splitlines()[0])
    p.add_argument("scenario", type=Path, help="scenario file (.toml) or resolved scenario (.json)")
    p.add_argument("--port", type=int, required=True, help="the app's UDP port (the plant sends to it)")
    p.add_argument("--peer-port", type=int, default=None,
                   help="the plant's offboard port: the only sender taken (default: the first whole frame's)")
    p.add_argument("--out", type=Path, required=True, help="the run folder")
    p.add_argument("--record", action="store_true", help="write flight.rrd (rerun) with the plant's part")
    p.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU")
    args = p.parse_args(argv)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    try:
        scenario = _load(args.scenario)
        plan = flight_plan(scenario)
        recording = RecordingPlan.make(args.out / "flight.rrd") if args.record else None
        record, recorder = asyncio.run(fly_scenario(scenario, plan, args.port, args.out, recording,
                                                           peer_port=args.peer_port))
    except (ScenarioError, RecordingError) as exc:
        emit("error", str(exc))
        return 2
    except ConnectionError as exc:
        emit("error", str(exc))
        return 3
    emit("done", {"outcome": record["outcome"], "reason": record["reason"]})
    if recorder is not None:
        sys.stdin.readline()                  # the runner has stopped the plant: its part is complete
        emit("recording", recorder.close().line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
