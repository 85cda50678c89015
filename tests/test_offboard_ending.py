"""How a flight ended (offboard.flight.core.ending.Ending), the take-off preparation (offboard.flight.core.takeoff) and the link requests
(offboard.flight.link_setup): pure rules, driven directly."""
from __future__ import annotations

import numpy as np
import pytest

from mavlink_bridge import mavlink
from offboard.controllers.base import Estimate
from offboard.controllers.registry import make_controller
from offboard.flight.core.ending import Ending, internal_error
from offboard.flight.core.flight_types import Cause, FlightError, FlightSetup
from offboard.flight.core.takeoff import prepare_reference
from offboard.flight.link_setup import COMMAND_ATTEMPTS, LOCKSTEP_COMMAND_ATTEMPTS, command_attempts, telemetry_requests
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle


def test_the_first_cause_wins():
    end = Ending()
    assert end.result() == (Cause.DONE, "flight complete: landed and disarmed")
    assert end.first(Cause.LOST, "vehicle lost") and not end.first(Cause.ERROR, "later")
    assert end.result() == (Cause.LOST, "vehicle lost")


def test_a_shutdown_problem_refuses_a_clean_flight_and_amends_any_other():
    clean = Ending()
    clean.after_shutdown(Cause.DONE, "not landed 30 s after the Land command", interrupts=0, signal="Ctrl-C",
                         taken_over=False)
    assert clean.result() == (Cause.REFUSED, "not landed 30 s after the Land command")
    lost = Ending()
    lost.first(Cause.LOST, "vehicle lost")
    lost.after_shutdown(Cause.LOST, "the vehicle is silent", interrupts=0, signal="Ctrl-C", taken_over=False)
    assert lost.result() == (Cause.LOST, "vehicle lost; the vehicle is silent")


def test_a_landing_after_an_interrupt_divergence_or_take_over_is_said():
    interrupted = Ending()
    interrupted.first(Cause.INTERRUPTED, "interrupted (SIGTERM): landing")
    interrupted.after_shutdown(Cause.INTERRUPTED, "", interrupts=1, signal="SIGTERM", taken_over=False)
    assert interrupted.reason == "interrupted (SIGTERM): landed and disarmed"
    diverged = Ending()
    diverged.first(Cause.DIVERGED, "divergence guard: tilt 70 deg")
    diverged.after_shutdown(Cause.DIVERGED, "", interrupts=0, signal="Ctrl-C", taken_over=False)
    assert diverged.reason == "divergence guard: tilt 70 deg; landed and disarmed"


def test_the_judge_fails_a_clean_flight_and_names_a_ground_strike_on_any_other():
    clean = Ending()
    clean.after_judge(Cause.DONE, "ground contact at t = 3 s", struck=True)
    assert clean.result() == (Cause.GROUND, "ground contact at t = 3 s")
    lost = Ending()
    lost.first(Cause.LOST, "vehicle lost")
    lost.after_judge(Cause.LOST, "ground contact at t = 3 s", struck=True)
    assert lost.result() == (Cause.LOST, "vehicle lost; ground contact at t = 3 s")
    lost.after_judge(Cause.LOST, "never took off", struck=False)
    assert lost.reason == "vehicle lost; ground contact at t = 3 s"


def _setup(spec="hover:z=2"):
    nominal = load_vehicle("os4")
    return FlightSetup(endpoint="udpin:127.0.0.1:0", nominal=nominal, controller=make_controller("amrise", nominal),
                       trajectory=from_spec(spec), duration_s=5.0)


def _standing(p_enu, yaw_rad=0.0):
    q = np.array([[np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2)]])
    z = np.zeros((1, 3))
    return Estimate(p_enu=np.array([p_enu], dtype=float), v_enu=z, a_enu=z, q_enu_flu=q, omega_flu=z,
                    omega_dot_flu=z)


def test_the_take_off_starts_where_the_vehicle_stands_and_plans_the_flight():
    reference, plan, judge = prepare_reference(_setup(), _standing((1.0, -2.0, 0.1), yaw_rad=0.5))
    start = reference.sample(0.0)
    np.testing.assert_allclose(start.p_enu, [1.0, -2.0, 0.1])
    assert start.yaw == pytest.approx(0.5)
    assert plan.takeoff_s == reference.takeoff_duration_s > 0 and plan.track_s == 5.0 and plan.prestream_s == 1.0
    assert judge.ground_z_enu == pytest.approx(0.1)       # the ground is where it stands


def test_a_take_off_that_cannot_reach_the_trajectory_is_one_line():
    with pytest.raises(FlightError) as err:
        prepare_reference(_setup(), _standing((float("nan"), 0.0, 0.0)))
    assert err.value.cause is Cause.ERROR and str(err.value).startswith("take-off from [nan  0.  0.] m: ")


def test_the_link_requests_and_command_attempts():
    assert command_attempts(lockstep=False) == COMMAND_ATTEMPTS == 10
    assert command_attempts(lockstep=True) == LOCKSTEP_COMMAND_ATTEMPTS == 3
    requests = telemetry_requests(250.0)
    assert [(p[0], p[1], required) for p, _, required in requests] == [
        (mavlink.MAVLINK_MSG_ID_ODOMETRY, 4000.0, True), (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 4000.0, True),
        (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e5, False)]
    assert requests[0][1] == "requesting ODOMETRY at 250 Hz"


def test_a_bug_is_one_line_saying_where():
    try:
        {}["missing"]
    except KeyError as exc:
        line = internal_error(exc)
    assert line.startswith("internal error at test_offboard_ending.py:") and line.endswith(": KeyError: 'missing'")
    assert internal_error(ValueError("never raised")) == "internal error: ValueError: never raised"


def test_a_take_over_claims_landed_and_disarmed_only_when_the_vehicle_says_so():
    """Issue 28: forged heartbeats made the app stop and say "landed and disarmed" with the vehicle hovering."""
    ending = Ending()
    ending.first(Cause.REFUSED, "the vehicle disarmed during the trajectory: its failsafe or another client took over")
    ending.after_shutdown(Cause.REFUSED, "", interrupts=0, signal="", taken_over=True, down=False)
    cause, reason = ending.result()
    assert "landed and disarmed" not in reason.replace("does not say landed and disarmed", "")
    assert reason.endswith("the vehicle's own state does not say landed and disarmed: its failsafe is in charge")
    ending = Ending()
    ending.first(Cause.REFUSED, "taken over")
    ending.after_shutdown(Cause.REFUSED, "", interrupts=0, signal="", taken_over=True, down=True)
    assert ending.result()[1] == "taken over; landed and disarmed"
