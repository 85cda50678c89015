"""`sitl-plant --lockstep` (docs/lockstep.md) driven by a plain pymavlink client over real UDP: time advances
only by setpoints, runs with the same seed are identical, and the plant falls back to real time (and fails safe)
when the setpoints stop."""
from __future__ import annotations

import socket

import pytest

from plant_harness import OFFBOARD, M, PlantProcess

PERIOD_US = 4000


class LockstepClient:
    """A bound socket on the plant's remote port and pymavlink's codec; every datagram's messages are kept."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(5.0)
        self.mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.mav.robust_parsing = True
        self.addr = None
        self.log: list = []

    def recv(self) -> list:
        data, self.addr = self.sock.recvfrom(65535)
        msgs = self.mav.parse_buffer(data) or []
        self.log.extend(msgs)
        return msgs

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def command(self, cmd: int, *params: float) -> int:
        self.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params)))))
        while True:
            for m in self.recv():
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result

    def step(self, thrust: float, echo_ms: int):
        """One setpoint; the next ODOMETRY (the last message of the datagram the step produces)."""
        self.send(M.MAVLink_set_attitude_target_message(echo_ms, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.0, thrust))
        while True:
            for m in self.recv():
                if m.get_type() == "ODOMETRY" and m.time_usec > echo_ms * 1000:
                    return m

    def close(self):
        self.sock.close()


def fly(tmp_path, seed: int, steps: int = 400) -> tuple[list, dict]:
    """Connect, arm in OFFBOARD between setpoints, climb and hover; all telemetry after the first setpoint."""
    with PlantProcess(tmp_path, "--lockstep", "--seed", str(seed)) as plant:
        c = LockstepClient(plant.remote_port)
        while not any(m.get_type() == "HEARTBEAT" for m in c.recv()):
            pass
        c.log.clear()
        odo = c.step(0.0, 0)
        assert odo.time_usec == PERIOD_US
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        times = [odo.time_usec]
        for k in range(steps):
            odo = c.step(0.85 if k < 150 else 0.75, odo.time_usec // 1000)   # climb, then about hover
            times.append(odo.time_usec)
        c.close()
        rc, stats, _ = plant.stop()
    assert rc == 0
    assert times == [PERIOD_US * (k + 1) for k in range(len(times))]     # one period per setpoint, no gaps
    return c.log, stats


def payloads(log):
    """What must repeat exactly: every message's type and payload (SYSTEM_TIME carries the wall clock)."""
    return [(m.get_type(), bytes(m.get_payload())) for m in log if m.get_type() != "SYSTEM_TIME"]


def test_same_seed_same_telemetry(tmp_path):
    log_a, stats_a = fly(tmp_path, seed=3)
    log_b, _ = fly(tmp_path, seed=3)
    log_c, _ = fly(tmp_path, seed=4)
    assert len(log_a) > 800
    assert payloads(log_a) == payloads(log_b)
    assert payloads(log_a) != payloads(log_c)                # the sensor noise follows the seed
    types = {m.get_type() for m in log_a}
    assert {"ODOMETRY", "HIGHRES_IMU", "HEARTBEAT", "ATTITUDE", "SYS_STATUS", "COMMAND_ACK"} <= types
    final = [m for m in log_a if m.get_type() == "ODOMETRY"][-1]
    assert final.z < -1.0                                    # it flew (NED: up is -z)
    assert stats_a["server"]["lockstep_steps"] == 401 and stats_a["server"]["late_setpoints"] == 0
    assert stats_a["final_state"]["p_enu_m"][2] == pytest.approx(-final.z, abs=0.05)


def test_setpoints_stop_real_time_fallback_fails_safe(tmp_path):
    with PlantProcess(tmp_path, "--lockstep", "--lockstep-timeout", "0.2") as plant:
        c = LockstepClient(plant.remote_port)
        while c.addr is None:
            c.recv()
        odo = c.step(0.0, 0)
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        for _ in range(100):
            odo = c.step(0.5, odo.time_usec // 1000)
        # silence: after 0.2 s of wall time the plant runs in real time, its failsafe lands the vehicle
        mode_left = None
        while mode_left is None:
            for m in c.recv():
                if m.get_type() == "HEARTBEAT" and m.custom_mode != OFFBOARD:
                    mode_left = m
        t_failsafe = max(m.time_usec for m in c.log if m.get_type() == "ODOMETRY")
        assert t_failsafe - odo.time_usec <= 1_100_000       # COM_OF_LOSS_T of simulated time (+ a stream period)
        c.close()
        rc, stats, _ = plant.stop()
    assert stats["server"]["realtime_fallbacks"] == 1
