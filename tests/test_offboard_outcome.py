"""The outcome judge (offboard.flight.core.outcome) on synthetic telemetry: what makes a flight complete, and what does not."""
from __future__ import annotations

import pytest

from offboard.controllers.metrics import GROUND_CONTACT_M
from offboard.flight.core.outcome import TOUCHDOWN_SPEED_MAX_M_S, OutcomeJudge
from offboard.flight.core.sequencer import Phase

DT = 0.004          # 250 Hz


def fly(judge: OutcomeJudge, t: float, phase: Phase, z0: float, z1: float, duration_s: float,
        ref_z: float | None = 2.0, armed: bool = True) -> float:
    """Straight vertical flight from z0 to z1 [m] in duration_s; the plant's ground stops it at z = 0 with v = 0."""
    n = max(1, round(duration_s / DT))
    vz = (z1 - z0) / duration_s
    for k in range(n + 1):
        z = z0 + vz * k * DT
        on_ground = z <= 0.0
        judge.observe(phase, t + k * DT, max(z, 0.0), 0.0 if on_ground else vz, armed, ref_z)
    return t + n * DT


def normal_flight(judge: OutcomeJudge, land_speed: float = 0.7) -> None:
    t = fly(judge, 0.0, Phase.TAKEOFF, 0.0, 0.0, 1.0, ref_z=0.0)     # rest on the ground
    t = fly(judge, t, Phase.TAKEOFF, 0.0, 2.0, 4.0)
    t = fly(judge, t, Phase.TRACK, 2.0, 2.0, 10.0)
    t = fly(judge, t, Phase.LAND, 2.0, -0.01, 2.0 / land_speed)
    fly(judge, t, Phase.DISARM, 0.0, 0.0, 0.5)


def test_a_normal_flight_is_complete_with_its_touchdown_speed():
    judge = OutcomeJudge(0.0)
    normal_flight(judge)
    assert judge.verdict() is None and not judge.struck
    assert judge.touchdown_speed_m_s == pytest.approx(0.7, rel=0.02)


def test_a_landing_faster_than_the_limit_is_a_hard_landing():
    judge = OutcomeJudge(0.0)
    normal_flight(judge, land_speed=TOUCHDOWN_SPEED_MAX_M_S + 0.5)
    verdict = judge.verdict()
    assert verdict.startswith("hard landing: ") and verdict.endswith(f"limit {TOUCHDOWN_SPEED_MAX_M_S:g} m/s)")
    assert float(verdict.split()[2]) == pytest.approx(TOUCHDOWN_SPEED_MAX_M_S + 0.5, abs=0.02), verdict
    assert judge.struck


def test_a_ground_strike_in_the_trajectory_is_named_with_time_and_speed():
    """Issue 17: lying on the ground is 2 m of error, under the guard's 3 m, and the app said "flight complete"."""
    judge = OutcomeJudge(0.0)
    t = fly(judge, 0.0, Phase.TAKEOFF, 0.0, 2.0, 4.0)
    t = fly(judge, t, Phase.TRACK, 2.0, -0.01, 1.0)                  # falls at 2 m/s
    t = fly(judge, t, Phase.TRACK, 0.0, 0.0, 10.0)                   # and lies there
    t = fly(judge, t, Phase.LAND, 0.0, 0.0, 1.0)
    verdict = judge.verdict()
    assert verdict == "ground contact at t = 5.0 s (in the track), 2.0 m/s", verdict
    assert judge.struck


def test_contact_counts_only_once_lifted_off_and_where_the_reference_is_in_the_air():
    judge = OutcomeJudge(10.0)                                       # the ground is where the vehicle started
    t = fly(judge, 0.0, Phase.TAKEOFF, 10.0, 10.0, 1.0, ref_z=10.0)  # resting before the climb: no contact
    t = fly(judge, t, Phase.TAKEOFF, 10.0, 12.0, 2.0)
    t = fly(judge, t, Phase.TRACK, 12.0, 10.0 + GROUND_CONTACT_M / 2, 4.0, ref_z=10.0)   # a trajectory to the ground
    assert judge.contact is None


def test_a_vehicle_that_never_took_off_is_not_complete():
    judge = OutcomeJudge(0.0)
    t = fly(judge, 0.0, Phase.TAKEOFF, 0.0, 0.0, 5.0, armed=False)
    fly(judge, t, Phase.TRACK, 0.0, 0.0, 10.0, armed=False)
    assert judge.verdict() == ("never took off: at most 0.00 m above the start (lift-off is 0.2 m); the vehicle "
                               "never reported itself armed")
    assert not judge.struck


def test_a_flight_that_ends_in_the_air_is_not_complete():
    judge = OutcomeJudge(0.0)
    t = fly(judge, 0.0, Phase.TAKEOFF, 0.0, 2.0, 4.0)
    fly(judge, t, Phase.LAND, 2.0, 1.5, 1.0)
    assert judge.verdict() == "no touchdown seen: the flight ended 1.50 m above the start"


def test_no_verdict_for_a_flight_that_never_reached_the_take_off():
    judge = OutcomeJudge(0.0)
    judge.observe(Phase.PRESTREAM, 0.0, 0.0, 0.0, False, None)
    assert judge.verdict() is None


def test_a_drifted_height_estimate_lands_by_the_land_detector():
    """A real EKF's height may end decimetres above the start: the land detector's ON_GROUND is the touchdown."""
    judge = OutcomeJudge(0.0)
    t = fly(judge, 0.0, Phase.TAKEOFF, 0.0, 2.0, 4.0)
    t = fly(judge, t, Phase.LAND, 2.0, 0.2, 1.8 / 0.7)               # the estimate stops at 0.2 m
    judge.observe(Phase.LAND, t + DT, 0.2, 0.0, True, None, landed=True)
    assert judge.verdict() is None and judge.touchdown_speed_m_s == pytest.approx(0.7, rel=0.02)
