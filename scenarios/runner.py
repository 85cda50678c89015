"""`scenarios run`: each flight scenario over real MAVLink, the offboard app and an `sitl-plant` in two processes.

Per scenario, in its run folder (default runs/<timestamp>/<scenario>/):
1. the ground station (scenarios.ground_station) binds the plant's GCS port and listens;
2. the flight process (`python -m scenarios.flight`) binds the app's port and reports ready;
3. the plant starts with `plant.toml`, the configuration written from the scenario (true parameters sampled
   here, disturbance times moved from trajectory time to plant time, ports, lockstep period = control period);
4. the flight process flies and writes flight.json; the runner then waits until the ground station sees the
   vehicle landed and disarmed (or LANDING_TIMEOUT_S), stops the plant (its statistics go to plant-stats.json),
   lets the flight process merge the recording, and writes result.json and summary.md (atomically).
Many scenarios are tasks of the execution engine (scenarios.engine: in-process, a local or an external Dask
cluster), one flight per task: the worker allocates its own ports, and a lockstep pair of processes is pinned to
the worker's CPU (a lockstep request-response pair runs faster on one vCPU than across two:
../shared/reference/performance-notes.md). Ctrl-C terminates every child (a worker that dies takes its flight's
processes with it: PR_SET_PDEATHSIG); the scenarios that finished keep their complete files.
"""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mavlink_bridge.transport import free_udp_ports
from offboard.cli.children import spawn_async
from scenarios.criteria import evaluate
from scenarios.files import dumps_toml, versions, write_atomic, write_json
from scenarios.flight import FlightPlan, flight_plan
from scenarios.ground_station import GroundStation, VehicleWatch
from scenarios.report import run_index_markdown, write_flight_result
from scenarios.schema import Scenario
from scenarios.tasks import race

READY_TIMEOUT_S = 60.0          # flight process: imports, numba cache, bind
LANDING_TIMEOUT_S = 150.0       # wall time for the vehicle to be down and disarmed once the app is done
STOP_TIMEOUT_S = 5.0            # SIGINT (SIGTERM for the flight process), then this long, then SIGKILL
MERGE_TIMEOUT_S = 120.0         # the recording merge (rerun rrd merge)
ORPHAN_EXIT_S = 60.0            # the plant exits by itself when its app has been gone this long, disarmed on the ground
# Wall time without setpoints before a lockstep plant falls back to real time (plant default 0.5 s): a little
# more, so that a loaded machine (a CI job, another run) does not turn a scheduling hiccup into real time.
LOCKSTEP_TIMEOUT_S = 1.5


def flight_timeout_s(s: Scenario) -> float:
    """Wall-clock bound of one flight: real time with a margin, or lockstep at a pessimistic 1x."""
    return 60.0 + 3.0 * (s.duration_s + 120.0)


# --- the plant's configuration -----------------------------------------------------------------------------------
def shift_disturbance(table: dict, offset_s: float) -> dict:
    """The scenario's disturbance (times in trajectory time) in plant time: every switch-on moved by offset_s, and
    sinusoids (which run in absolute time) re-phased so they read the same against trajectory time."""
    out = {}
    for target, entries in table.items():
        entries = [entries] if isinstance(entries, dict) else entries
        moved = []
        for e in entries:
            e = dict(e)
            if e.get("kind") == "paper_sinusoid":      # A [sin t, cos t, sin t] from t0 (default 0.5 N, 15 s)
                a = e.get("amplitude_n", 0.5)
                e = {"kind": "sinusoid", "amplitude_n": [a, a, a], "omega_rad_s": 1.0,
                     "phase_rad": [0.0, math.pi / 2, 0.0], "t0_s": e.get("t0_s", 15.0)}
            if e.get("kind") != "off":
                e["t0_s"] = e.get("t0_s", 0.0) + offset_s
            if e.get("kind") == "sinusoid":
                w = e["omega_rad_s"]
                e["phase_rad"] = [p - w * offset_s for p in e.get("phase_rad", [0.0, 0.0, 0.0])]
            moved.append(e)
        out[target] = moved
    return out


@dataclass(frozen=True)
class Ports:
    app: int            # the flight process binds it; the plant's offboard link sends to it
    plant: int          # the plant's offboard link
    gcs: int            # the plant's ground-station link
    station: int        # our ground station binds it; the plant's GCS link sends to it

    @classmethod
    def free(cls) -> "Ports":
        """Free ports for the app and the plant; `station` is 0 until the ground station has bound its own."""
        return cls(*free_udp_ports(3), station=0)


def plant_config(s: Scenario, plan: FlightPlan, ports: Ports, cpu: int | None) -> dict:
    """The `sitl-plant --config` table of a scenario."""
    config = {"vehicle": s.vehicle, "seed": s.seed}
    if cpu is not None:
        config["cpu"] = cpu
    config["uncertainty"] = {"deltas": s.true_deltas()}      # sampled here, recorded in result.json
    if s.disturbance:
        config["disturbance"] = shift_disturbance(s.disturbance, plan.trajectory_start_s)
    config["initial"] = {"position_enu_m": list(plan.start_position_enu), "yaw_rad": plan.start_yaw_rad}
    for key, table in (("imu", s.sensors), ("link", s.link), ("failsafe", s.failsafe), ("params", s.px4_params)):
        if table:
            config[key] = table
    config["lockstep"] = {"enabled": s.clock == "lockstep", "period_s": 1.0 / s.rate_hz,
                          "timeout_s": LOCKSTEP_TIMEOUT_S}
    # The ground station of a run only listens: its link takes no flight-critical input from anyone (issue 28).
    config["mavlink"] = {"offboard_port": ports.plant, "offboard_remote_port": ports.app, "gcs_port": ports.gcs,
                         "gcs_remote_port": ports.station, "gcs_read_only": True}
    return config


# --- processes ---------------------------------------------------------------------------------------------------
class RunProblem(Exception):
    """A scenario could not be flown to the end (one line); it fails with this as its reason."""


async def _spawn(args: list[str], log: Path, *, stdin=None, stdout=None) -> asyncio.subprocess.Process:
    """A child that dies with the thread that started it (offboard.cli.children), so that a killed engine worker
    (SIGKILL, a cancelled local cluster) leaves no flight or plant behind."""
    with open(log, "wb") as f:       # the child keeps its own descriptor
        return await spawn_async(args, stdin=stdin, stdout=stdout if stdout else f, stderr=f,
                                 start_new_session=True)


def reap_leftovers(run_dir: Path, timeout_s: float = STOP_TIMEOUT_S) -> list[int]:
    """After an interrupt: wait for every process whose command line names `run_dir` (a flight process or a plant
    that an engine worker started, told to stop by its parent-death signal) to exit, SIGKILL what is left after
    `timeout_s`; the pids that had to be killed. This process and its ancestors are never touched."""
    def leftovers() -> list[int]:
        mine, pids = {os.getpid(), os.getppid()}, []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and int(entry.name) not in mine:
                with contextlib.suppress(OSError):
                    if str(run_dir).encode() in (entry / "cmdline").read_bytes():
                        pids.append(int(entry.name))
        return pids
    deadline = time.monotonic() + timeout_s
    while (left := leftovers()) and time.monotonic() < deadline:
        time.sleep(0.05)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return left


async def _stop(proc: asyncio.subprocess.Process | None, sig: int = signal.SIGINT) -> None:
    if proc is None or proc.returncode is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(sig)
    try:
        async with asyncio.timeout(STOP_TIMEOUT_S):
            await proc.wait()
    except TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


async def _message(proc: asyncio.subprocess.Process, timeout_s: float, what: str) -> tuple[str, object]:
    """The next message of the flight process, a one-key JSON object on its own line: (kind, value). Other lines
    (a library printing to stdout) are skipped."""
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                line = await proc.stdout.readline()
                if not line:
                    break
                with contextlib.suppress(ValueError):
                    message = json.loads(line)
                    if isinstance(message, dict) and len(message) == 1:
                        break
    except TimeoutError:
        raise RunProblem(f"flight process: no {what} within {timeout_s:g} s") from None
    if not line:
        await proc.wait()
        raise RunProblem(f"flight process exited with status {proc.returncode} before {what} (see app.log)")
    (kind, value), = message.items()
    if kind == "error":
        raise RunProblem(f"flight process: {value}")
    return kind, value


@dataclass
class _Run:
    """The processes and findings of one scenario run."""

    scenario: Scenario
    run_dir: Path
    cpu: int | None
    record: bool
    ports: Ports = field(default_factory=Ports.free)
    station: GroundStation | None = None
    worker: asyncio.subprocess.Process | None = None
    plant: asyncio.subprocess.Process | None = None
    flight: dict | None = None
    recording: str | None = None
    config: dict = field(default_factory=dict)

    async def fly(self) -> None:
        s, d = self.scenario, self.run_dir
        plan = flight_plan(s)
        # The station binds a port the kernel picks and holds it, so nothing can take it before the plant sends
        self.station = await GroundStation.open(0)
        self.ports = dataclasses.replace(self.ports, station=self.station.conn.endpoint.local_address[1])
        self.config = plant_config(s, plan, self.ports, self.cpu)
        write_atomic(d / "plant.toml", dumps_toml(self.config, f"sitl-plant configuration of scenario {s.name}"))
        write_json(d / "scenario.json", s.to_dict())
        argv = [sys.executable, "-m", "scenarios.flight", str(d / "scenario.json"), "--port", str(self.ports.app),
                "--peer-port", str(self.ports.plant), "--out", str(d)]
        argv += (["--record"] if self.record else []) + ([] if self.cpu is None else ["--cpu", str(self.cpu)])
        self.worker = await _spawn(argv, d / "app.log", stdin=asyncio.subprocess.PIPE,
                                   stdout=asyncio.subprocess.PIPE)
        _, ready = await _message(self.worker, READY_TIMEOUT_S, "ready line")
        self.plant = await _spawn([sys.executable, "-m", "sitl_plant", "--config", str(d / "plant.toml"),
                                   "--stats", str(d / "plant-stats.json"), "--exit-when-orphaned", f"{ORPHAN_EXIT_S:g}",
                                   *ready["plant_args"]], d / "plant.log")
        await _message(self.worker, flight_timeout_s(s), "end of flight")
        self.flight = json.loads((d / "flight.json").read_text())
        await self._wait_landed()

    async def _wait_landed(self) -> None:
        """Until the vehicle is down and disarmed (it may still be landing on its own), the plant exits, or
        LANDING_TIMEOUT_S."""
        await race(self.station.wait_for(lambda w: w.landed_and_disarmed, LANDING_TIMEOUT_S), self.plant.wait())
        if self.plant.returncode is not None:
            raise RunProblem(f"sitl-plant exited with status {self.plant.returncode} during the flight "
                             f"(see plant.log)")
        if not self.station.watch.landed_and_disarmed:
            raise RunProblem(f"not landed and disarmed {LANDING_TIMEOUT_S:g} s after the flight process finished")

    async def finish(self) -> None:
        """Stop the plant (statistics file), let the flight process merge the recording, close the station."""
        await _stop(self.plant)
        if self.worker is not None and self.worker.returncode is None and self.flight is not None and self.record:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError, RunProblem):
                self.worker.stdin.write(b"plant-stopped\n")
                await self.worker.stdin.drain()
                _, self.recording = await _message(self.worker, MERGE_TIMEOUT_S, "recording line")
        await _stop(self.worker, signal.SIGTERM)
        if self.station is not None:
            await self.station.close()

    def result(self, problem: str, wall_s: float) -> dict:
        s = self.scenario
        watch = self.station.watch if self.station is not None else VehicleWatch()
        rows = evaluate(s.criteria, self.flight, watch, problem)
        stats_path = self.run_dir / "plant-stats.json"
        return {"scenario": s.name, "description": s.description, "source": s.source,
                "passed": all(r["passed"] for r in rows), "failed": [r["name"] for r in rows if not r["passed"]],
                "criteria": rows, "flight": self.flight, "wall_s": wall_s, "seed": s.seed, "clock": s.clock,
                "vehicle": {"final": watch.final(), "failsafe": watch.failsafe, "modes": watch.modes,
                            "statustexts": watch.statustexts},
                "plant": json.loads(stats_path.read_text()) if stats_path.exists() else None,
                "true_deltas": self.config.get("uncertainty", {}).get("deltas"), "plant_config": self.config,
                "recording": self.recording, "versions": versions(), "scenario_resolved": s.to_dict()}


async def run_one(s: Scenario, run_dir: Path, cpu: int | None, record: bool) -> dict:
    """Fly one scenario and write its result files; the result dict."""
    run_dir.mkdir(parents=True, exist_ok=True)
    run, problem, t0 = _Run(s, run_dir, cpu, record), "", time.monotonic()
    try:
        await run.fly()
    except RunProblem as exc:
        problem = str(exc)
    finally:
        await run.finish()            # also when cancelled (Ctrl-C): no child outlives the runner
    result = run.result(problem, time.monotonic() - t0)
    write_flight_result(run_dir, result)
    return result


# --- many scenarios ------------------------------------------------------------------------------------------------
MARKER = ".engine-token"        # in the client's run folder: a worker that reads the same token shares the folder


@dataclass(frozen=True)
class FlightTask:
    """One engine task: a scenario flown on whichever worker gets it."""

    scenario: Scenario
    out_dir: str                # the client's run folder
    token: str                  # the client's MARKER content
    record: bool


def fly(task: FlightTask) -> dict:
    """Fly one scenario on this worker, on ports it allocates itself (Ports.free, the station's port 0): into the
    client's run folder when this host sees it (a LocalCluster, a shared --out), else in a temporary folder
    whose files come back in the reply. {"result": ..., "files": {relative path: bytes} | None}."""
    s, out = task.scenario, Path(task.out_dir)
    cpu = _worker_cpu() if s.clock == "lockstep" else None
    if _shares(out, task.token):
        return {"result": asyncio.run(run_one(s, out / s.name, cpu, task.record)), "files": None}
    with tempfile.TemporaryDirectory(prefix=f"flight-{s.name}-") as tmp:
        run_dir = Path(tmp) / s.name
        result = asyncio.run(run_one(s, run_dir, cpu, task.record))
        files = {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    return {"result": result, "files": files}


def _shares(out: Path, token: str) -> bool:
    try:
        return (out / MARKER).read_text() == token
    except OSError:
        return False


def _worker_cpu() -> int | None:
    """The CPU of this worker's lockstep pair (a pair runs faster on one vCPU than across two): worker k of a
    LocalCluster takes CPU k; in-process CPU 0 of ours; a named worker of an external cluster none."""
    cpus = sorted(os.sched_getaffinity(0))
    try:
        from distributed import get_worker
        name = get_worker().name
    except (ImportError, ValueError):
        return cpus[0]
    return cpus[name % len(cpus)] if isinstance(name, int) else None


def _landed(reply, task: FlightTask, out_dir: Path) -> dict:
    """The client's copy of a task's reply: its files written into the run folder; a lost task as a failed run."""
    if isinstance(reply, dict):
        for rel, data in (reply["files"] or {}).items():
            path = out_dir / task.scenario.name / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, data)
        return reply["result"]
    s = task.scenario                        # engine.Failed: the worker died under it twice
    rows = evaluate(s.criteria, None, VehicleWatch(), f"not flown: {reply.reason}")
    result = {"scenario": s.name, "description": s.description, "source": s.source, "passed": False,
              "failed": [r["name"] for r in rows if not r["passed"]], "criteria": rows, "flight": None,
              "wall_s": math.nan, "seed": s.seed, "clock": s.clock, "versions": versions(),
              "scenario_resolved": s.to_dict()}
    (out_dir / s.name).mkdir(parents=True, exist_ok=True)
    write_flight_result(out_dir / s.name, result)
    return result


def progress_line(i: int, n: int, result: dict) -> str:
    verdict = "PASS" if result["passed"] else "FAIL"
    failed = [c for c in result["criteria"] if not c["passed"]]
    detail = "; ".join(f"{c['name']}: {_short(c['measured'])} (bound {c['bound']})" for c in failed)
    return f"[{i}/{n}] {result['scenario']}: {verdict} in {result['wall_s']:.1f} s" + (f": {detail}" if detail else "")


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def run_all(scenarios: list[Scenario], out_dir: Path, engine, *, record: bool = True,
            progress: Callable[[str], None] = print) -> list[dict]:
    """Every scenario as one task of `engine` (scenarios.engine.Engine); results in the given order. The run
    index out_dir/summary.md is rewritten (atomically) after each scenario, so an interrupted run keeps it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    token = os.urandom(16).hex()
    write_atomic(out_dir / MARKER, token)
    done: dict[str, dict] = {}
    # real-time flights first (they mostly wait), then the lockstep ones in the given order
    order = sorted(scenarios, key=lambda s: s.clock == "lockstep")
    tasks = [FlightTask(s, str(out_dir.resolve()), token, record) for s in order]
    try:
        for j, reply in engine.map(fly, tasks, key="flight"):
            result = _landed(reply, tasks[j], out_dir)
            done[result["scenario"]] = result
            write_atomic(out_dir / "summary.md", run_index_markdown(
                [done[x.name] for x in scenarios if x.name in done],
                [x.name for x in scenarios if x.name not in done]))
            progress(progress_line(len(done), len(scenarios), result))   # after: a line seen is a result kept
    finally:
        (out_dir / MARKER).unlink(missing_ok=True)
    return [done[s.name] for s in scenarios]
