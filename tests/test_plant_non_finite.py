"""A non-finite simulated state never stops the plant: it is reported, the vehicle is disarmed (system status
CRITICAL) and put back at rest on the ground below its last finite position, and the link keeps answering.

The rule is tested on the vehicle core directly (no socket, thread or private field). Then, end to end, the
state is broken through the server's PlantHook (`on_step`, the ground-truth hook, used here as a test hook) in
an in-process server on real loopback UDP sockets; a pymavlink client flies and watches it. The telemetry builders
are also fed non-finite and absurd states directly: none may raise. (A finite value beyond float32 would make the
bridge's float packing raise; the server counts such a state as non-finite and resets it before any telemetry.)
"""
from __future__ import annotations

import asyncio
import math
import threading

import numpy as np
import pytest

from mavlink_bridge import Link
from plant_harness import M, OFFBOARD, command, free_udp_ports, heartbeat, rates, wait_for
from pymavlink import mavutil
from sitl_plant import commander
from sitl_plant import telemetry
from sitl_plant.commander import Commander
from sitl_plant.config import Home, config_from_dict
from sitl_plant.core import NON_FINITE_TEXT, PlantHook
from sitl_plant.model import IDX_P, IDX_Q, IDX_V
from sitl_plant.sensors import ImuNoise, Sensors
from sitl_plant.server import PlantServer
from test_plant_core import flying_core, rates_setpoint, texts

ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
TEXT = "Simulation: vehicle state not finite"


@pytest.mark.parametrize("broken", [math.nan, math.inf, 1e39])    # 1e39: finite, but beyond float32
def test_a_non_finite_state_is_reported_disarmed_critical_and_reset_below_the_last_finite_position(broken):
    core, replies = flying_core()
    p_before = core.plant.x[0, IDX_P].copy()
    qw, qx, qy, qz = core.plant.x[0, IDX_Q]
    yaw_before = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    onboard_before = core.onboard
    replies.clear()
    core.plant.x[0, IDX_V] = broken
    core.advance(core.steps_per_tick)

    assert (M.MAV_SEVERITY_CRITICAL, NON_FINITE_TEXT) in texts(replies)
    assert core.non_finite_states == 1
    assert not core.commander.armed and core.commander.system_status == M.MAV_STATE_CRITICAL
    x = core.plant.x[0]
    assert np.isfinite(x).all()
    # at rest on the ground below the last finite position, level, same yaw, motors stopped
    assert x[IDX_P] == pytest.approx([p_before[0], p_before[1], 0.0], abs=0.05)
    assert x[IDX_V] == pytest.approx([0, 0, 0], abs=1e-9)
    qw, qx, qy, qz = x[IDX_Q]
    assert math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)) == pytest.approx(yaw_before, abs=1e-3)
    assert abs(qx) < 1e-6 and abs(qy) < 1e-6
    assert core.onboard is not onboard_before                          # the on-board loops restarted
    assert core.plant.u_cmd_rad_s[0] == pytest.approx([0, 0, 0, 0])


def test_a_reset_with_no_finite_position_left_goes_to_the_initial_pose():
    core, replies = flying_core(initial={"position_enu_m": [1.0, -2.0, 0.0], "yaw_rad": math.radians(30.0)})
    core.plant.x[0, :] = math.nan                   # position and attitude too: nothing finite to keep
    core.advance(1)
    core.plant.x[0, :] = math.nan
    core.advance(1)
    assert core.non_finite_states == 2
    x = core.plant.x[0]
    assert x[IDX_P] == pytest.approx([1.0, -2.0, 0.0], abs=1e-9)
    qw, qx, qy, qz = x[IDX_Q]
    assert math.degrees(math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))) == pytest.approx(30.0)


def test_after_a_reset_the_vehicle_arms_again_and_the_critical_status_clears():
    core, replies = flying_core()
    core.plant.x[0, IDX_V] = math.nan
    core.advance(core.steps_per_tick)
    for _ in range(5):
        core.accept_setpoint(rates_setpoint(0.0))
        core.advance(core.steps_per_tick)
    assert core.handle(commander.Arm()).result == M.MAV_RESULT_ACCEPTED
    assert core.commander.system_status == M.MAV_STATE_ACTIVE


class BreakVelocityOnce(PlantHook):
    """After `at_m` of climb, once: the velocity becomes NaN (position and attitude stay finite)."""

    def __init__(self, at_m: float) -> None:
        self.at_m, self.p_enu = at_m, None

    def on_step(self, t, plant) -> None:
        if self.p_enu is None and plant.x[0, 2] > self.at_m:
            self.p_enu = plant.x[0, IDX_P].copy()
            plant.x[0, 3:6] = np.nan


class InProcessPlant:
    """PlantServer on its own event loop in a thread; `stop()` ends it and re-raises what serve() raised."""

    def __init__(self, hook) -> None:
        self.port, self.remote_port = free_udp_ports(2)
        self.config = config_from_dict({"mavlink": {"offboard_port": self.port,
                                                    "offboard_remote_port": self.remote_port, "gcs": False}})
        self.hook, self.error, self.server = hook, None, None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        try:
            self.server = PlantServer(self.config, (self.hook,))
            await self.server.open()
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            self._ready.set()
            try:
                await self.server.serve(self._stop)
            finally:
                self.server.close()
        except Exception as exc:          # surfaced by stop()
            self.error = exc
            self._ready.set()

    def start(self) -> None:
        self._thread.start()
        assert self._ready.wait(30.0) and self.error is None, self.error

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)
        assert not self._thread.is_alive()
        if self.error is not None:
            raise self.error


def test_a_non_finite_state_is_reported_and_reset_and_the_plant_keeps_answering():
    hook = BreakVelocityOnce(at_m=0.5)
    plant = InProcessPlant(hook)
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{plant.remote_port}", source_system=245, source_component=190,
                                   dialect="common")
    plant.start()
    try:
        assert heartbeat(c) is not None
        for _ in range(10):
            rates(c, 0.0)
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED

        def climbing(m):
            rates(c, 0.85)                 # the stream goes on while we wait (one setpoint per message read)
            return m.get_type() == "STATUSTEXT" and m.text == TEXT
        text = wait_for(c, climbing, ["STATUSTEXT", "ODOMETRY"], 10.0)
        assert text is not None and text.severity == M.MAV_SEVERITY_CRITICAL
        hb = heartbeat(c, lambda m: not m.base_mode & ARMED)
        assert hb is not None and hb.system_status == M.MAV_STATE_CRITICAL and hb.custom_mode == OFFBOARD
        odo = wait_for(c, lambda m: True, "ODOMETRY", 2.0)
        assert all(map(math.isfinite, (odo.x, odo.y, odo.z, odo.vx, odo.vy, odo.vz)))
        # at rest on the ground below the last finite position (NED: x north = ENU y)
        assert (odo.x, odo.y, odo.z) == pytest.approx((hook.p_enu[1], hook.p_enu[0], 0.0), abs=1e-6)
        assert wait_for(c, lambda m: m.lat != 0, "GLOBAL_POSITION_INT", 2.0) is not None
        # still answering, and it can fly again: arming clears the CRITICAL status
        assert command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
        rates(c, 0.0)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        hb = heartbeat(c, lambda m: m.base_mode & ARMED)
        assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
    finally:
        c.close()
        plant.stop()
    stats = plant.server.stats_dict()["server"]
    assert stats["non_finite_states"] == 1 and stats["handler_errors"] == 0


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30])
def test_no_telemetry_builder_raises_on_a_non_finite_or_absurd_state(value):
    x = np.zeros(17)
    x[6] = 1.0
    x[[0, 1, 2, 3, 4, 5, 10, 11, 12]] = value
    if not math.isfinite(value):
        x[6:10] = value
    sensors = Sensors(ImuNoise(), seed=1)
    imu = lambda: sensors.sample(1.0, x[3:6], x[10:13], x[6:10], 488.0 + x[2])   # noqa: E731
    link = Link(1, 1)
    with np.errstate(invalid="ignore", over="ignore"):     # inf arithmetic in the frame conversions is expected
        snap = telemetry.Snapshot(1.0, x, Commander(), Home(), imu, np.full(5, value), lambda: 0, 0)
        for build in telemetry.BUILDERS.values():
            link.encode(build(snap))               # packs every field: an int field out of range would raise
