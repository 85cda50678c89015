"""The offboard app over real MAVLink: `offboard --udp PORT` and `sitl-plant` as real subprocesses on loopback UDP.

Every test uses its own free ports. Synchronisation is on the processes' output lines and exits; the timeouts
only bound a wait for a hung process. The plant lands at 1 m/s here (`MPC_LAND_SPEED`; PX4's default is 0.7, and
the app judges a touchdown above 1.5 m/s a hard landing, offboard/flight/core/outcome.py) so the landing is short.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from plant_harness import LAND, M, PlantProcess, free_udp_ports, heartbeat, read_line
from test_simulate import HELIX_RMS_BOUND_M

from offboard.flight.core.flight_types import (EXIT_INTERRUPTED, EXIT_LOST, EXIT_NO_VEHICLE, EXIT_OK, EXIT_REFUSED,
                                               EXIT_USAGE)

REPO = Path(__file__).resolve().parents[1]
HANG_S = 120.0          # bounds a wait for a process that hangs; never a timing assertion
# Over MAVLink the loop has one lockstep period of transport delay and an estimate from telemetry (filtered gyro
# derivative instead of the in-process sensor model); both modes fly the in-process bound. Measured (lockstep,
# December 2026): 1.47 cm in either mode; rates mode 3.1 cm before its rate setpoint led the vehicle's rate loop
# (offboard/controllers/rate_path.py), 6.5-7.1 cm before the app told the adaptive MRISE that the vehicle makes
# the torque on this path (set_torque_applied(False)).
RMS_BOUND_M = {"actuator": HELIX_RMS_BOUND_M, "rates": HELIX_RMS_BOUND_M}
RMS = re.compile(r"position RMS ([\d.]+) m")


@pytest.fixture
def fast_land(tmp_path) -> str:
    cfg = tmp_path / "plant.toml"
    cfg.write_text("[params]\nMPC_LAND_SPEED = 1.0\n")
    return str(cfg)


def offboard(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "offboard.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(REPO)))


def wait_line(proc: subprocess.Popen, pattern: str) -> list[str]:
    """stdout lines up to and including the first that matches `pattern`."""
    lines: list[str] = []
    deadline = time.monotonic() + HANG_S
    while time.monotonic() < deadline:
        line = read_line(proc.stdout, deadline)     # not readline(): see plant_harness.read_line
        if not line:
            break
        lines.append(line)
        if re.search(pattern, line):
            return lines
    raise AssertionError(f"no line matching {pattern!r}; got {''.join(lines)}{proc.stderr.read()}")


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=HANG_S)
    return proc.returncode, out, err


def test_helix_in_lockstep_flies_lands_and_disarms_in_both_modes(tmp_path, fast_land):
    """The issue's main flight, 30 s of the lifted helix, once per setpoint mode; the two fly at the same time
    (each pair of processes in lockstep is one request-response chain, so two chains share the two CPUs)."""
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p_act, \
            PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p_rates:
        apps = {mode: offboard(*plant.app_link(), "--lockstep", "--mode", mode)
                for mode, plant in (("actuator", p_act), ("rates", p_rates))}
        results = {mode: finish(app) for mode, app in apps.items()}
        plants = {"actuator": p_act.stop(), "rates": p_rates.stop()}
    for mode, (rc, out, err) in results.items():
        assert rc == EXIT_OK, out + err
        assert "mode OFFBOARD" in out and "armed" in out and "landing (AUTO.LAND)" in out
        assert "disarm accepted" in out and "30.0 s trajectory" in out
        assert "flight complete: landed and disarmed" in out
        rms = float(RMS.search(out).group(1))
        print(f"{mode}: position RMS {rms:.4f} m over the 30 s trajectory phase")
        assert rms < RMS_BOUND_M[mode], out
        prc, stats, _ = plants[mode]
        server = stats["server"]
        assert prc == 0 and server["handler_errors"] == 0 and server["setpoints_refused"] == 0
        assert server["late_setpoints"] == 0, "every setpoint echoes the sample it was computed from"
        assert server["lockstep_steps"] > 34.0 / 0.004


def test_a_lockstep_flight_is_deterministic(tmp_path, fast_land):
    """Same plant configuration, same app: the same simulated flight to the last bit (docs/lockstep.md 6)."""
    finals = []
    for _ in range(2):
        with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as plant:
            rc, out, err = finish(offboard(*plant.app_link(), "--lockstep", "--trajectory",
                                           "figure8", "--duration", "2"))
            _, stats, _ = plant.stop()
        assert rc == EXIT_OK, out + err
        # Lockstep steps, not sim_time_s: once the app has exited the plant falls back to real time until it is
        # stopped (docs/lockstep.md 6), so its final clock depends on the wall time of the stop.
        finals.append((stats["server"]["lockstep_steps"], stats["final_state"], RMS.search(out).group(0)))
    assert finals[0] == finals[1]


def test_plant_killed_mid_flight_ends_the_app_with_a_clear_reason_and_a_valid_recording(tmp_path, fast_land):
    from offboard.logs.rrd import verify
    log = tmp_path / "flight.rrd"
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as plant:
        app = offboard(*plant.app_link(), "--lockstep", "--log", str(log))
        wait_line(app, r"\] track: ")
        plant.proc.kill()
        t_kill = time.monotonic()
        rc, out, err = finish(app)
        elapsed = time.monotonic() - t_kill
    print(f"app exit {elapsed:.2f} s after the plant was killed")
    assert rc == EXIT_LOST, out + err
    assert re.fullmatch(r"offboard: error: telemetry lost: no ODOMETRY for 0\.5\d s.*\(exit 5\)\n", err), err
    assert "Traceback" not in out + err
    assert log.exists() and verify(log) is None


def test_app_killed_mid_flight_leaves_the_landing_to_the_plant_failsafe(tmp_path, fast_land):
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land, gcs=True) as plant:
        gcs = plant.client(port=plant.gcs_remote_port)
        app = offboard(*plant.app_link(), "--lockstep", "--trajectory", "hover:z=1.5",
                       "--duration", "60")
        wait_line(app, r"\] track: ")
        app.kill()
        app.communicate(timeout=HANG_S)
        landing = heartbeat(gcs, lambda m: m.custom_mode == LAND, timeout=30.0)
        disarmed = heartbeat(gcs, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=60.0)
        prc, stats, _ = plant.stop()
    assert landing is not None, "the plant's offboard-loss failsafe did not switch to Land"
    assert disarmed is not None, "the vehicle was not disarmed after the failsafe landing"
    assert prc == 0 and stats["server"]["realtime_fallbacks"] >= 1


def test_ctrl_c_mid_flight_lands_and_disarms(tmp_path, fast_land):
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as plant:
        app = offboard(*plant.app_link(), "--lockstep", "--trajectory", "hover:z=1.5",
                       "--duration", "60")
        wait_line(app, r"\] track: ")
        app.send_signal(signal.SIGINT)
        rc, out, err = finish(app)
    assert rc == EXIT_INTERRUPTED, out + err
    assert "interrupted (Ctrl-C): landing" in out and "landing (AUTO.LAND)" in out and "disarm accepted" in out
    assert err == f"offboard: error: interrupted (Ctrl-C): landed and disarmed (exit {EXIT_INTERRUPTED})\n"


@pytest.mark.timing
def test_a_real_time_flight_at_a_fixed_rate(tmp_path, fast_land):
    """`offboard --udp` without --lockstep against a real-time plant: the fixed-rate loop flies it too."""
    with PlantProcess(tmp_path, "--config", fast_land) as plant:
        rc, out, err = finish(offboard(*plant.app_link(), "--trajectory", "hover:z=1",
                                       "--duration", "1"))
        prc, stats, _ = plant.stop()
    assert rc == EXIT_OK, out + err
    steps = int(re.search(r"timing: (\d+) control steps", out).group(1))
    assert steps > 250 * 4 and stats["server"]["setpoints_accepted"] >= steps - 5
    assert stats["server"]["lockstep_steps"] == 0


def test_a_signed_link_flies_with_the_app_talking_first(tmp_path, fast_land):
    """--connect udpout: the app sends first from a port of its own, so the plant is asked to latch its first
    sender (--latch-first, PX4's rule; its remote port has nobody); signed."""
    from mavlink_bridge import write_key
    key = tmp_path / "key.hex"
    write_key(key, bytes(range(32)))
    with PlantProcess(tmp_path, "--lockstep", "--latch-first", "--config", fast_land, "--signing-key",
                      str(key)) as plant:
        rc, out, err = finish(offboard("--connect", f"udpout:127.0.0.1:{plant.port}", "--lockstep", "--signing-key",
                                       str(key), "--trajectory", "hover:z=1", "--duration", "1"))
        _, stats, _ = plant.stop()
    assert rc == EXIT_OK, out + err
    link = stats["links"]["offboard"]["link"]
    assert link["unsigned_refused"] == link["bad_signatures"] == 0 and "0 dropped as invalid" in out


def test_no_vehicle_on_the_port_times_out_clearly():
    (port,) = free_udp_ports(1)
    rc, out, err = finish(offboard("--udp", str(port), "--connect-timeout", "0.5"))
    assert rc == EXIT_NO_VEHICLE
    # A cold numba cache (a fresh clone running this file alone) adds the "compiling ..." notice lines first.
    lines = [line for line in err.splitlines() if not line.startswith(("compiling ", "compiled "))]
    assert lines == [f"offboard: error: no vehicle on udpin:127.0.0.1:{port}: no HEARTBEAT from an autopilot within "
                     f"0.5 s (expected PX4 or `sitl-plant` sending to this port); link udp 127.0.0.1:{port} <-> "
                     f"127.0.0.1:14580 (pinned) (exit 3)"]
    assert "Traceback" not in out


def test_a_port_in_use_is_named():
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        rc, out, err = finish(offboard("--udp", str(port)))
    assert rc == EXIT_USAGE and f"udp 127.0.0.1:{port} is already in use" in err and "Traceback" not in err


class FakeVehicle(threading.Thread):
    """A pymavlink vehicle for the refusals a well-behaved plant never makes: sends HEARTBEAT (of `mav_type`) and
    telemetry at 50 Hz to the app's port, ACKs SET_MESSAGE_INTERVAL and refuses DO_SET_MODE with a STATUSTEXT."""

    def __init__(self, port: int, mav_type: int = M.MAV_TYPE_QUADROTOR):
        super().__init__(daemon=True)
        from pymavlink import mavutil
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                            dialect="common")
        self.mav_type = mav_type
        self.stop = threading.Event()

    def run(self) -> None:
        t = 0
        while not self.stop.wait(0.02):
            t += 20_000
            mav = self.c.mav
            mav.heartbeat_send(self.mav_type, M.MAV_AUTOPILOT_PX4, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 24 | 4 << 16,
                               M.MAV_STATE_STANDBY)
            mav.highres_imu_send(t, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x1FFF)
            mav.odometry_send(t, 1, 1, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [float("nan")] * 21,
                              [float("nan")] * 21, 0, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)
            while (m := self.c.recv_match(type="COMMAND_LONG", blocking=False)) is not None:
                if m.command == M.MAV_CMD_DO_SET_MODE:
                    mav.statustext_send(M.MAV_SEVERITY_CRITICAL, b"Switching to Offboard is currently not available")
                    mav.command_ack_send(m.command, M.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, 245, 190)
                else:
                    mav.command_ack_send(m.command, M.MAV_RESULT_ACCEPTED, 0, 0, 245, 190)


def fly_against_fake_vehicle(mav_type: int = M.MAV_TYPE_QUADROTOR) -> tuple[int, str, str]:
    """`offboard --udp PORT --peer any` against a FakeVehicle of `mav_type` (it sends from a port of its own):
    (exit status, stdout, stderr)."""
    (port,) = free_udp_ports(1)
    app = offboard("--udp", str(port), "--peer", "any")
    vehicle = FakeVehicle(port, mav_type)
    vehicle.start()
    try:
        return finish(app)
    finally:
        vehicle.stop.set()
        vehicle.join()


def test_a_refused_mode_switch_quotes_the_vehicle_and_the_result():
    rc, out, err = fly_against_fake_vehicle()
    assert rc == EXIT_REFUSED, out + err
    assert "MAV_RESULT_TEMPORARILY_REJECTED" in err and "Switching to Offboard is currently not available" in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_a_vehicle_that_is_not_a_multicopter_is_refused():
    rc, out, err = fly_against_fake_vehicle(M.MAV_TYPE_FIXED_WING)
    assert rc == EXIT_NO_VEHICLE
    assert err == "offboard: error: vehicle 1/1 is MAV_TYPE_FIXED_WING, not a multicopter: refusing to fly it (exit 3)\n"


@pytest.mark.parametrize("args, message", [
    (["--rate", "0"], "argument --rate: must be in (0, 1000], got '0'"),
    (["--udp", "udpout:127.0.0.1:5"], "--udp binds; use --connect"),
    (["--connect", "14540"], "--connect needs udpout:HOST:PORT"),
    (["--trajectory", "spiral"], "unknown trajectory 'spiral'"),
    (["--trajectory", "helix"], "takeoff"),
    (["--vehicle", "nosuch"], "nosuch: no such vehicle"),
    (["--controller", "pid"], "controller: unknown 'pid' (known: "),
    (["--log", "flight.txt"], "expected a file name ending in .rrd"),
])
def test_bad_values_are_one_line_and_exit_2(args, message):
    rc, out, err = finish(offboard("--udp", "0", *args))
    assert rc == 2 and err.startswith("offboard: error: ") and err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize("sig, name", [(signal.SIGTERM, "SIGTERM"), (signal.SIGHUP, "SIGHUP")])
def test_sigterm_and_sighup_mid_flight_land_like_ctrl_c_and_finish_the_recording(tmp_path, fast_land, sig, name):
    """Service managers and `timeout` send SIGTERM, a closed terminal SIGHUP: the app lands, prints its summary
    and closes its recording as after Ctrl-C (issue 17)."""
    from offboard.logs.rrd import verify
    log = tmp_path / "flight.rrd"
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as plant:
        app = offboard(*plant.app_link(), "--lockstep", "--trajectory", "hover:z=1.5",
                       "--duration", "60", "--log", str(log))
        wait_line(app, r"\] track: ")
        app.send_signal(sig)
        rc, out, err = finish(app)
    assert rc == EXIT_INTERRUPTED, out + err
    assert f"interrupted ({name}): landing" in out and "landing (AUTO.LAND)" in out and "disarm accepted" in out
    assert "offboard: flown: " in out and "offboard: recording " in out
    assert err == f"offboard: error: interrupted ({name}): landed and disarmed (exit {EXIT_INTERRUPTED})\n"
    assert log.is_file() and verify(log) is None


def test_a_flight_that_never_started_leaves_an_existing_recording_as_it_was(tmp_path):
    """`--log existing.rrd` with no vehicle: nothing flew, so the earlier recording is kept byte for byte and no
    part file is left behind (issue 17)."""
    (port,) = free_udp_ports(1)
    log = tmp_path / "existing.rrd"
    log.write_bytes(b"an earlier flight")
    rc, out, err = finish(offboard("--udp", str(port), "--connect-timeout", "1", "--log", str(log)))
    assert rc == EXIT_NO_VEHICLE, out + err
    assert log.read_bytes() == b"an earlier flight" and sorted(p.name for p in tmp_path.iterdir()) == [log.name]
    assert f"not written: nothing flew: {log} left as it was" in out


@pytest.mark.timing
def test_a_real_time_flight_that_misses_deadlines_says_so_within_two_seconds(tmp_path, fast_land):
    """The app descheduled for 300 ms (SIGSTOP, as a loaded machine does) right after OFFBOARD, about 1 s into
    its control loop: the warning names the fixes while it flies (issue 17)."""
    with PlantProcess(tmp_path, "--config", fast_land) as plant:
        app = offboard(*plant.app_link(), "--trajectory", "hover:z=1", "--duration", "2")
        before = wait_line(app, r"\] mode OFFBOARD")
        os.kill(app.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(app.pid, signal.SIGCONT)
        rc, out, err = finish(app)
    out = "".join(before) + out          # (on a loaded machine the warning may come before OFFBOARD)
    assert out.count("missing control deadlines") == 1, out + err
    warning = re.search(r"missing control deadlines: \d+% of the slots at t = ([\d.]+) s;.*--lockstep.*"
                        r"--rt-priority", out)
    assert warning, out + err
    assert float(warning.group(1)) <= 2.0


def test_an_unsigned_app_against_a_signed_plant_says_signing(tmp_path):
    """The plant signs and drops unsigned commands without an answer: the app's first command times out, and its
    one line says that the vehicle signs and which option is missing (issue 27 item 7), not only "no COMMAND_ACK"."""
    from mavlink_bridge import write_key
    key = tmp_path / "key.hex"
    write_key(key, bytes(range(32)))
    with PlantProcess(tmp_path, "--lockstep", "--signing-key", str(key)) as plant:
        rc, out, err = finish(offboard(*plant.app_link(), "--lockstep", "--trajectory", "hover:z=1",
                                       "--duration", "1"))
        _, stats, _ = plant.stop()
    assert rc != EXIT_OK and stats["links"]["offboard"]["link"]["unsigned_refused"] > 0
    line = [ln for ln in (out + err).splitlines() if "no COMMAND_ACK" in ln]
    assert line and "the vehicle signs its messages (MAVLink 2 signing) and ignores unsigned commands: give " \
                    "--signing-key with its key" in line[-1], out + err
