"""Test harness for the `sitl-plant` process: start it as a real subprocess on free ports, talk to it with
pymavlink's own mavutil (the independent client), stop it with SIGINT and read its statistics file.

Synchronisation is on events only: the banner line on stderr says the sockets are bound; messages are awaited
with recv_match timeouts that bound a wait but never replace one.
"""
from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavlink_bridge.transport import free_udp_ports  # noqa: E402,F401  (the tests import it from here)
from offboard.cli.children import spawn  # noqa: E402

M = mavutil.mavlink
REPO = Path(__file__).resolve().parents[1]


def read_line(stream, deadline: float) -> str | None:
    """The next line of a child's text pipe, or None if it does not come before `deadline` (time.monotonic()).

    Read from the file descriptor a byte at a time, never through the stream's buffer: select() sees only the OS
    pipe, so a buffered readline() that took two lines in one read (a cold plant's "compiled ..." and its banner)
    left the second in the buffer and select() waited for output that never came. "" at end of file."""
    fd = stream.fileno()
    data = bytearray()
    while True:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            return None
        byte = os.read(fd, 1)
        if not byte or byte == b"\n":
            return (data + byte).decode(errors="replace")
        data += byte
OFFBOARD = 6 << 16
HOLD = (3 << 24) | (4 << 16)
LAND = (6 << 24) | (4 << 16)
# Upper bound on the wait for the banner: the plant loads every numba kernel before it (warm cache: under 1 s) or
# compiles them (fresh checkout: about 27 s on this 2-CPU VM, longer under load).
STARTUP_TIMEOUT_S = 120.0
COMPILE_LINES = ("compiling ", "compiled ")   # sitl_plant.vehicle.jit's lines before the banner on a cold cache


class PlantProcess:
    """`with PlantProcess(tmp_path, "--lockstep") as plant:` ...; `plant.port` is where the plant listens,
    `plant.remote_port` where it sends (bind a client there), `plant.result` after exit: (rc, stats, stderr)."""

    def __init__(self, tmp_path: Path, *args: str, gcs: bool = False, env: dict | None = None):
        self.port, self.remote_port, self.gcs_port, self.gcs_remote_port = free_udp_ports(4)
        self.stats_path = tmp_path / f"stats-{self.port}.json"
        cmd = [sys.executable, "-m", "sitl_plant", "--port", str(self.port), "--remote-port", str(self.remote_port),
               "--stats", str(self.stats_path), *args]
        cmd += ["--gcs-port", str(self.gcs_port), "--gcs-remote-port", str(self.gcs_remote_port)] if gcs \
            else ["--no-gcs"]
        self.cmd = cmd
        self.env = dict(os.environ, **(env or {}))
        self.proc: subprocess.Popen | None = None
        self.banner = ""
        self.result: tuple[int, dict, str] | None = None

    def __enter__(self) -> "PlantProcess":
        self.proc = spawn(self.cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=self.env, text=True)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        self.banner = self.compiling = ""
        while not self.banner or self.banner.startswith(COMPILE_LINES):   # a cold cache: progress lines first
            self.compiling += self.banner
            line = read_line(self.proc.stderr, deadline)
            if line is None:
                self.proc.kill()
                raise RuntimeError("sitl-plant did not print its banner")
            self.banner = line or "(no banner: stderr closed)"
        if not self.banner.startswith("sitl-plant"):
            rest = self.proc.stderr.read()
            raise RuntimeError(f"sitl-plant failed to start: {self.banner}{rest}")
        return self

    def stop(self) -> tuple[int, dict, str]:
        if self.result is None:
            self.proc.send_signal(signal.SIGINT)
            _, err = self.proc.communicate(timeout=20)
            stats = json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}
            self.result = (self.proc.returncode, stats, err)
        return self.result

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.stop()

    def app_link(self) -> list[str]:
        """The offboard app's link options for this plant: bind its remote port, take the plant's port only."""
        return ["--udp", str(self.remote_port), "--peer", str(self.port)]

    def client(self, *, sysid: int = 245, compid: int = 190, port: int | None = None):
        """A mavutil client bound on the plant's remote port, after the first HEARTBEAT."""
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port or self.remote_port}", source_system=sysid,
                                       source_component=compid, dialect="common")
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None, "no HEARTBEAT from the plant"
        return c


def command(c, cmd: int, *params: float, target=(1, 1), timeout: float = 2.0):
    """COMMAND_LONG; the COMMAND_ACK's result for this command, or None."""
    p = list(params) + [0.0] * (7 - len(params))
    c.mav.command_long_send(target[0], target[1], cmd, 0, *p)
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        ack = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=t_end - time.monotonic())
        if ack is not None and ack.command == cmd:
            return ack.result
    return None


def wait_for(c, predicate, types, timeout: float):
    """The first message of `types` with predicate(msg) true, or None after `timeout` seconds."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        m = c.recv_match(type=types, blocking=True, timeout=max(0.0, t_end - time.monotonic()))
        if m is not None and predicate(m):
            return m
    return None


def drain(c) -> None:
    """Discard what is queued, so that the next read is fresh telemetry (the socket buffers old messages)."""
    while c.recv_match(blocking=False) is not None:
        pass


def heartbeat(c, predicate=lambda m: True, timeout: float = 3.0):
    return wait_for(c, lambda m: m.get_srcComponent() == 1 and predicate(m), "HEARTBEAT", timeout)


def rates(c, thrust: float, rates_frd=(0.0, 0.0, 0.0), time_boot_ms: int = 0):
    c.mav.set_attitude_target_send(time_boot_ms, 1, 1, 128, [1, 0, 0, 0], *rates_frd, thrust)


def int_param(value: float) -> int:
    """An INT32 parameter from PX4's byte-wise float encoding."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def int_wire(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]
