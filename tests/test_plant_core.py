"""The vehicle core's rules driven directly: no socket, thread, event loop or private field.

The lockstep rule: simulated time moves only when the driver advances it, one lockstep period per accepted
setpoint. The non-finite reset rule is tested the same way in tests/test_plant_non_finite.py (`flying_core`).
"""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as M

from mavlink_bridge import messages
from mavlink_bridge.px4 import Px4Mode
from sitl_plant import commander
from sitl_plant import setpoints
from sitl_plant.config import config_from_dict
from sitl_plant.core import PlantHook, VehicleCore


def rates_setpoint(thrust: float) -> setpoints.Setpoint:
    return setpoints.attitude_target(M.MAVLink_set_attitude_target_message(
        0, 1, 1, messages.ATTITUDE_MASK_RATES_THRUST, [1, 0, 0, 0], 0.0, 0.0, 0.0, thrust))


class Recorder(PlantHook):
    """A hook that can break the state once, and keeps every event."""

    def __init__(self) -> None:
        self.steps, self.events = 0, []

    def on_step(self, t, plant) -> None:
        self.steps += 1

    def on_event(self, t, text, level="INFO") -> None:
        self.events.append(text)


def flying_core(climb_to_m: float = 0.5, **config) -> tuple[VehicleCore, list[commander.Reply]]:
    """A core armed in OFFBOARD on a rates + thrust stream, climbed to `climb_to_m`."""
    replies: list[commander.Reply] = []
    core = VehicleCore(config_from_dict({"mavlink": {"gcs": False}, **config}), replies.append)
    for _ in range(10):
        core.accept_setpoint(rates_setpoint(0.0))
        core.advance(core.steps_per_tick)
    assert core.handle(commander.SetMode(1, 6, 0)).result == M.MAV_RESULT_ACCEPTED
    assert core.handle(commander.Arm()).result == M.MAV_RESULT_ACCEPTED
    while core.plant.x[0, 2] < climb_to_m:
        core.accept_setpoint(rates_setpoint(0.85))
        core.advance(core.steps_per_tick)
        assert core.t < 10.0, "the vehicle never climbed"
    return core, replies


def texts(replies) -> list[tuple[int, str]]:
    return [(s.severity, s.text) for r in replies for s in r.texts]


def test_time_moves_only_when_the_driver_advances_it_one_lockstep_period_per_step():
    core = VehicleCore(config_from_dict({"mavlink": {"gcs": False}, "lockstep": {"enabled": True,
                                                                                  "period_s": 0.008}}))
    hook = Recorder()
    core.hooks = (hook,)
    assert core.lockstep_steps * core.config.physics.dt_s == pytest.approx(0.008)
    t0 = core.t
    core.accept_setpoint(rates_setpoint(0.0))       # a setpoint alone moves nothing: the server advances
    assert core.t == t0 and hook.steps == 0
    for k in range(1, 6):
        core.advance(core.lockstep_steps)
        assert core.t == pytest.approx(t0 + k * 0.008, abs=1e-12)
    # the on-board controller ran once per 4 ms tick boundary, the hook once per physics chunk
    assert hook.steps == 5 * core.lockstep_steps // core.steps_per_tick


def test_a_mode_change_is_reported_once_and_offboard_makes_the_flight_tasks_forget():
    core, _ = flying_core(climb_to_m=0.2)
    assert core.mode_changed() is Px4Mode.OFFBOARD
    assert core.mode_changed() is None
    assert core.handle(commander.Land()).result == M.MAV_RESULT_ACCEPTED
    assert core.mode_changed() is Px4Mode.AUTO_LAND
