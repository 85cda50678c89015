"""The app's control step (offboard.flight.core.control_step), driven directly: an estimate and a flight time in, the setpoint
and the step's verdicts out; no socket, no flight object. The setpoints are decoded with the real codec."""
from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.controllers.base import Controller, Estimate
from offboard.controllers.registry import CONTROLLERS, make_controller
from offboard.flight.core.control_step import CONTROL_DT_MAX_S, ControlStep
from offboard.flight.core.guard import GuardLimits
from offboard.flight.core.sequencer import FlightPlan, Phase, SetpointKind
from offboard.flight.core.setpoints import SetpointMode
from offboard.flight.warm_up import warm_up
from offboard.trajectories.segments import WithTakeoff
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle

RATE_HZ = 250.0
DT = 1.0 / RATE_HZ


def resting(z: float = 0.0, tilt_rad: float = 0.0) -> Estimate:
    q = np.array([[math.cos(tilt_rad / 2), math.sin(tilt_rad / 2), 0.0, 0.0]])
    return Estimate(p_enu=np.array([[0.0, 0.0, z]]), v_enu=np.zeros((1, 3)), a_enu=np.zeros((1, 3)),
                    q_enu_flu=q, omega_flu=np.zeros((1, 3)), omega_dot_flu=np.zeros((1, 3)))


class Recording(Controller):
    """A controller wrapper that records the times it was updated at (what the dt bookkeeping hands it)."""

    def __init__(self, inner):
        self.inner, self.name, self.times = inner, inner.name, []

    def reset(self, *args):
        self.inner.reset(*args)

    def update(self, t, est, ref):
        self.times.append(t)
        return self.inner.update(t, est, ref)

    def signals(self):
        return self.inner.signals()

    def lambda_hat(self):
        return self.inner.lambda_hat()


def control_step(controller="amrise", mode=SetpointMode.ACTUATOR, guard=GuardLimits(), lockstep=False):
    nominal = load_vehicle("os4")
    ctrl = Recording(make_controller(controller, nominal))
    step = ControlStep(ctrl, nominal, mode, RATE_HZ, guard, target=(1, 1), lockstep=lockstep)
    reference = WithTakeoff(from_spec("hover:z=2"))
    step.start(reference, FlightPlan(takeoff_s=reference.takeoff_duration_s, track_s=5.0))
    return step, ctrl


def test_idle_and_hold_before_the_controller_takes_over_send_setpoints_without_running_it():
    step, ctrl = control_step()
    idle = step.step(SetpointKind.IDLE, 0.0, 0, resting(), True, stale=False)
    assert idle.msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and list(idle.msg.controls[:4]) == [0.0] * 4
    assert idle.cmd is None and ctrl.times == [] and step.t_control0 is None


def test_the_first_control_step_resets_the_controller_and_enters_the_take_off():
    step, ctrl = control_step()
    first = step.step(SetpointKind.CONTROL, 10.0, 10_000_000, resting(), True, stale=False)
    assert step.t_control0 == 10.0 and first.phase is Phase.TAKEOFF and first.cmd is not None
    assert ctrl.times == [0.0] and step.track.k == 1
    second = step.step(SetpointKind.CONTROL, 10.0 + DT, 10_004_000, resting(), True, stale=False)
    assert second.phase is None and ctrl.times == [0.0, pytest.approx(DT)]


def test_stale_telemetry_holds_and_the_hold_counts_as_one_control_period():
    step, ctrl = control_step()
    for k in range(3):
        step.step(SetpointKind.CONTROL, k * DT, k, resting(), True, stale=False)
    for k in range(3, 53):                                # 200 ms of stale telemetry: held, not integrated
        held = step.step(SetpointKind.CONTROL, k * DT, k, resting(), True, stale=True)
        assert held.cmd is None and held.msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
    step.step(SetpointKind.CONTROL, 53 * DT, 53, resting(), True, stale=False)
    assert step.stats.stale_steps == 50 and step.stats.long_gaps == 0
    assert ctrl.times[-1] - ctrl.times[-2] == pytest.approx(DT)        # one period, not 51


def test_in_lockstep_stale_is_not_held():
    step, ctrl = control_step(lockstep=True)
    result = step.step(SetpointKind.CONTROL, 0.0, 0, resting(), True, stale=True)
    assert result.cmd is not None and step.stats.stale_steps == 0


def test_a_long_gap_between_updates_integrates_as_one_period_and_is_counted():
    step, ctrl = control_step()
    step.step(SetpointKind.CONTROL, 0.0, 0, resting(), True, stale=False)
    step.step(SetpointKind.CONTROL, 0.124, 124, resting(), True, stale=False)     # a 124 ms stall
    assert 0.124 > CONTROL_DT_MAX_S and step.stats.long_gaps == 1
    assert ctrl.times == [0.0, pytest.approx(DT)]


def test_the_guard_stops_the_step_and_the_last_command_holds():
    step, ctrl = control_step()
    step.step(SetpointKind.CONTROL, 0.0, 0, resting(), True, stale=False)
    tipped = step.step(SetpointKind.CONTROL, DT, 1, resting(tilt_rad=math.radians(70)), False, stale=False)
    assert tipped.diverged == "divergence guard: tilt 70 deg > 60 deg at t = 0.00 s"
    assert tipped.cmd is None and len(ctrl.times) == 1


def test_a_controller_failure_is_a_verdict_not_an_exception():
    step, ctrl = control_step()
    step.step(SetpointKind.CONTROL, 0.0, 0, resting(), True, stale=False)
    bad = resting(z=math.nan)
    result = step.step(SetpointKind.CONTROL, DT, 1, bad, False, stale=False)
    assert result.diverged is not None and "not finite" in result.diverged    # the guard sees it first
    step, ctrl = control_step()
    step.step(SetpointKind.CONTROL, 0.0, 0, resting(), True, stale=False)

    def fails(t, est, ref):
        raise ZeroDivisionError("division by zero")
    ctrl.update = fails
    result = step.step(SetpointKind.CONTROL, DT, 1, resting(), False, stale=False)
    assert result.failed == "controller amrise failed at t = 0.004 s: ZeroDivisionError: division by zero"
    assert result.cmd is None
    assert result.msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET"          # the last command, re-stamped


@pytest.mark.parametrize("controller", list(CONTROLLERS))
@pytest.mark.parametrize("mode", list(SetpointMode))
def test_warm_up_runs_every_per_step_call_of_each_controller_and_mode(controller, mode):
    nominal = load_vehicle("os4")
    from offboard.flight.core.flight_types import FlightSetup
    s = FlightSetup(endpoint="udpin:127.0.0.1:14540", nominal=nominal, controller=make_controller(controller, nominal),
                    trajectory=from_spec("helix:z=2"), duration_s=30.0, mode=mode)
    warm_up(s)
    assert s.controller.signals()          # the controller was run (and is reset again when it takes over)
