"""The take-off from where the vehicle stands: its reference (take-off onto the trajectory, then the trajectory),
the flight plan's durations and the outcome judge with the ground height, from the first complete estimate."""
from __future__ import annotations

import numpy as np

from offboard.controllers.base import Estimate
from offboard.flight.core.flight_types import Cause, FlightError, FlightSetup
from offboard.flight.core.outcome import OutcomeJudge
from offboard.flight.core.sequencer import FlightPlan
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.segments import WithTakeoff
from sitl_plant.vehicle.rotations import yaw_from_quat


def prepare_reference(setup: FlightSetup, est: Estimate) -> tuple[WithTakeoff, FlightPlan, OutcomeJudge]:
    """(reference, plan, judge) for a vehicle at `est`; FlightError(ERROR) with one line if the trajectory cannot
    be reached from there."""
    yaw = float(yaw_from_quat(est.q_enu_flu[0]))
    try:
        reference = WithTakeoff(setup.trajectory, start_position_enu=tuple(est.p_enu[0]), start_yaw=yaw)
    except TrajectoryError as exc:
        raise FlightError(Cause.ERROR, f"take-off from {np.round(est.p_enu[0], 2)} m: {exc}") from None
    plan = FlightPlan(takeoff_s=reference.takeoff_duration_s, track_s=setup.duration_s,
                      prestream_s=setup.prestream_s)
    return reference, plan, OutcomeJudge(float(est.p_enu[0, 2]))
