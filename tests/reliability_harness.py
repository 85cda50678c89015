"""Shared helpers of the reliability suite (tests/test_reliability_*.py): real `sitl-plant` and `offboard`
processes on free loopback ports, a pymavlink ground station on the plant's GCS link that watches what the vehicle
itself reports, seeded kill moments, and runs of independent flights two at a time.

Synchronisation is on events only: the plant's banner (its sockets are bound), the app's event lines, process
exits and the vehicle's own messages. Every timeout bounds a wait for a hung process; none is an assertion about
speed (the figures the suite reports are measured, and docs/reliability.md states them).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from plant_harness import free_udp_ports  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from offboard.cli.children import spawn
from scenarios.files import dumps_toml  # noqa: E402

M = mavutil.mavlink
REPO = Path(__file__).resolve().parents[1]
HANG_S = 90.0                   # bounds a wait for a process that hangs; never a timing assertion
# Landing fast keeps the kill loops short: MPC_LAND_SPEED above PX4's default 0.7 m/s, but a touchdown under the
# app's hard-landing limit (1.5 m/s, offboard/flight/core/outcome.py; at 3 m/s, as before issue 17, every landing is hard).
FAST_LAND = {"MPC_LAND_SPEED": 1.0}
OFFBOARD_MODE = 6 << 16
LAND_MODE = (6 << 24) | (4 << 16)
ON_GROUND_M = 0.3               # a disarmed vehicle below this height above its start is down (scenarios too)
RMS = re.compile(r"position RMS ([\d.]+) m, max ([\d.]+) m")
LINK = re.compile(r"link: (\d+) received, (\d+) sent, (\d+) lost \([\d.]+ %\), (\d+) dropped as invalid")
INPUT = re.compile(r"input: (\d+) datagrams; (\d+) telemetry samples refused")


def cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO), MAVLINK20="1")


class Lines:
    """The lines of a child's text stream, read by a thread, each stamped with time.monotonic() on arrival."""

    def __init__(self, stream) -> None:
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._eof = False
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            with self._cond:
                self.lines.append((time.monotonic(), line))
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait(self, pattern: str, timeout: float = HANG_S, start: int = 0) -> tuple[float, str] | None:
        """(arrival time, line) of the first line from index `start` matching `pattern`; None at EOF or timeout."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        i = start
        with self._cond:
            while True:
                while i < len(self.lines):
                    if rx.search(self.lines[i][1]):
                        return self.lines[i]
                    i += 1
                remaining = deadline - time.monotonic()
                if self._eof or remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def closed(self, timeout: float = HANG_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._eof, timeout)

    def last_before(self, t: float) -> str:
        """The last line that arrived before time t ('' if none)."""
        with self._cond:
            before = [line for when, line in self.lines if when <= t]
        return before[-1].rstrip() if before else ""

    @property
    def text(self) -> str:
        with self._cond:
            return "".join(line for _, line in self.lines)


# --- the vehicle as a ground station sees it -------------------------------------------------------------------
@dataclass
class VehicleState:
    armed: bool = False
    ever_armed: bool = False
    custom_mode: int | None = None
    system_status: int = 0
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED
    altitude_m: float = math.nan          # -z of LOCAL_POSITION_NED above the start [m]
    max_altitude_m: float = 0.0
    boot_s: float = 0.0                   # plant time of the last LOCAL_POSITION_NED
    failsafe: bool = False                # a "Failsafe" STATUSTEXT or MAV_STATE_CRITICAL while armed
    heartbeats: int = 0
    texts: list[str] = field(default_factory=list)

    @property
    def down_and_disarmed(self) -> bool:
        return (self.heartbeats > 0 and not self.armed and math.isfinite(self.altitude_m)
                and self.altitude_m < ON_GROUND_M
                and self.landed_state in (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_UNDEFINED))


class GroundStation:
    """A pymavlink ground station bound on the plant's GCS remote port (PX4's 14550): it only listens, in a thread,
    and keeps `state`; `wait(predicate, timeout)` waits on it. Port 0 (the default) binds a port the kernel picks
    and keeps it: give `port` to the plant (`Plant(gcs_remote_port=...)`), so nothing can take it in between."""

    def __init__(self, port: int = 0) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="common")
        self.port = self.conn.port.getsockname()[1]
        self.state = VehicleState()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except OSError:
                return
            if msg is None or msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
                continue
            with self._cond:
                self._take(msg)
                self._cond.notify_all()

    def _take(self, msg) -> None:
        s, kind = self.state, msg.get_type()
        if kind == "HEARTBEAT":
            s.heartbeats += 1
            s.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            s.ever_armed |= s.armed
            s.custom_mode, s.system_status = msg.custom_mode, msg.system_status
            s.failsafe |= s.armed and msg.system_status == M.MAV_STATE_CRITICAL
        elif kind == "EXTENDED_SYS_STATE":
            s.landed_state = msg.landed_state
        elif kind == "LOCAL_POSITION_NED":
            s.altitude_m = -float(msg.z)
            s.max_altitude_m = max(s.max_altitude_m, s.altitude_m)
            s.boot_s = msg.time_boot_ms * 1e-3
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            s.texts.append(text)
            s.failsafe |= text.startswith("Failsafe")

    def wait(self, predicate: Callable[[VehicleState], bool], timeout: float = HANG_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.state), timeout)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.conn.close()


# --- processes -----------------------------------------------------------------------------------------------
def _pin(proc: subprocess.Popen, cpu: int | None) -> None:
    """Pin a child (and the threads it starts later) to one CPU: a lockstep pair runs faster on one vCPU."""
    if cpu is not None:
        with contextlib.suppress(ProcessLookupError, OSError):
            os.sched_setaffinity(proc.pid, {cpu})


class Plant:
    """`sitl-plant` on free ports with a configuration table (written as plant.toml) and a statistics file.
    `port` is the plant's offboard port, `app_port` where it sends (the app binds it), `gcs_remote_port` the
    ground station's."""

    def __init__(self, workdir: Path, config: dict | None = None, *args: str, cpu: int | None = None,
                 gcs_remote_port: int | None = None) -> None:
        self.port, self.app_port, self.gcs_port, *rest = free_udp_ports(3 if gcs_remote_port else 4)
        self.gcs_remote_port = gcs_remote_port or rest[0]
        workdir.mkdir(parents=True, exist_ok=True)
        self.stats_path = workdir / "plant-stats.json"
        table = dict(config or {})
        table["mavlink"] = {**table.get("mavlink", {}), "offboard_port": self.port,
                            "offboard_remote_port": self.app_port, "gcs_port": self.gcs_port,
                            "gcs_remote_port": self.gcs_remote_port}
        self.config_path = workdir / "plant.toml"
        self.config_path.write_text(dumps_toml(table, "reliability suite"))
        self.cmd = [sys.executable, "-m", "sitl_plant", "--config", str(self.config_path), "--stats",
                    str(self.stats_path), *args]
        self.cpu = cpu
        self.proc: subprocess.Popen | None = None
        self.err: Lines | None = None

    def start(self) -> "Plant":
        self.proc = spawn(self.cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True, env=_env(), start_new_session=True)
        _pin(self.proc, self.cpu)
        self.err = Lines(self.proc.stderr)
        if self.err.wait(r"^sitl-plant ", timeout=60.0) is None:
            self.proc.kill()
            raise RuntimeError(f"sitl-plant did not start: {self.err.text}")
        return self

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        self.proc.wait(timeout=HANG_S)

    def stop(self) -> tuple[int, dict]:
        """SIGINT, then the exit status and the statistics ({} if the plant died without writing them)."""
        if self.alive:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.err.closed(5.0)
        stats = json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}
        return self.proc.returncode, stats


class App:
    """`offboard --udp PORT --peer PEER ...` (the fly subcommand) with its stdout and stderr read by threads.
    `peer`: the plant's offboard port (the only sender the app takes), or "any" (the first whole frame's)."""

    def __init__(self, port: int | str, *args: str, peer: int | str = "any", cpu: int | None = None) -> None:
        self.cmd = [sys.executable, "-m", "offboard.cli", "--udp", str(port), "--peer", str(peer), *args]
        self.cpu = cpu
        self.proc: subprocess.Popen | None = None
        self.out: Lines | None = None
        self.err: Lines | None = None
        self.t_exit: float | None = None

    def start(self) -> "App":
        self.proc = spawn(self.cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=_env(), start_new_session=True)
        _pin(self.proc, self.cpu)
        self.out, self.err = Lines(self.proc.stdout), Lines(self.proc.stderr)
        return self

    def wait(self, timeout: float = HANG_S) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"offboard hung; its output: {self.out.text}{self.err.text}") from None
        self.t_exit = time.monotonic()
        self.out.closed(10.0)
        self.err.closed(10.0)
        return rc

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        self.wait()

    @property
    def text(self) -> str:
        return self.out.text + self.err.text

    def tracking(self) -> tuple[float, float]:
        """(position RMS, max) [m] of the trajectory phase from the summary; NaN if it was never reached."""
        m = RMS.search(self.out.text)
        return (float(m.group(1)), float(m.group(2))) if m else (math.nan, math.nan)

    def link(self) -> dict[str, int]:
        """The summary's link counters: messages received, sent, lost, invalid; datagrams; refused samples."""
        m, n = LINK.search(self.out.text), INPUT.search(self.out.text)
        out = dict(zip(("received", "sent", "lost", "invalid"), map(int, m.groups()))) if m else {}
        return out | (dict(zip(("datagrams", "refused"), map(int, n.groups()))) if n else {})


@dataclass
class Flight:
    """One flight: ground station, plant and app; `close()` stops whatever is still running."""

    plant: Plant
    app: App
    gcs: GroundStation

    def fly_to_end(self) -> tuple[int, bool, int, dict]:
        """Wait for the app to end and the vehicle to be down and disarmed (as the ground station sees it), then
        close: (app exit status, down and disarmed, plant exit status, plant --stats)."""
        try:
            rc = self.app.wait(timeout=HANG_S)
            down = self.gcs.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
        finally:
            prc, stats = self.close()
        return rc, down, prc, stats

    def close(self) -> tuple[int, dict]:
        if self.app.proc is not None and self.app.proc.poll() is None:
            self.app.kill()
        result = self.plant.stop()
        self.gcs.close()
        return result


def start_flight(workdir: Path, config: dict, app_args: Iterable[str], *, lockstep: bool,
                 cpu: int | None = None) -> Flight:
    """Ground station first (it binds the plant's GCS remote port, a kernel-chosen one it holds), then the plant,
    then the app on the plant's remote port. A lockstep pair is pinned to `cpu`."""
    config = dict(config)
    config["lockstep"] = {**config.get("lockstep", {}), "enabled": lockstep}
    gcs = GroundStation()
    plant = Plant(workdir, config, cpu=cpu if lockstep else None, gcs_remote_port=gcs.port)
    try:
        plant.start()
    except RuntimeError:
        gcs.close()
        raise
    mode = ["--lockstep"] if lockstep else []
    app = App(plant.app_port, *mode, *app_args, peer=plant.port, cpu=cpu if lockstep else None).start()
    return Flight(plant, app, gcs)


def in_pairs(fn: Callable[[int, int | None], object], n: int, workers: int = 2) -> list:
    """fn(i, cpu) for i in range(n), `workers` at a time, worker k's flights pinned to CPU k (when there are
    enough CPUs): two lockstep chains share the machine's two CPUs, one each. Results in order."""
    free = list(cpus())
    lock = threading.Lock()

    def one(i: int):
        with lock:
            cpu = free.pop(0) if free else None
        try:
            return fn(i, cpu)
        finally:
            if cpu is not None:
                with lock:
                    free.append(cpu)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, range(n)))


def phase_at(app: App, t: float) -> str:
    """The app's flight phase at wall time t, from its last event line before t (what a kill interrupted)."""
    line = app.out.last_before(t)
    for pattern, phase in ((r"trajectory done|landing|AUTO\.LAND|Landing detected|disarm", "landing"),
                           (r"\] track: ", "trajectory"), (r"take-off|armed|Armed|Takeoff|OFFBOARD", "take-off"),
                           (r"vehicle \d+/\d+ on", "pre-stream")):
        if re.search(pattern, line):
            return phase
    return "connect"
