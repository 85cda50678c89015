"""Trajectory library (issue 3): flat outputs up to snap, yaw up to its second derivative, world ENU.

Every class implements `offboard.controllers.base.Trajectory`. See docs/trajectories.md.
"""
from offboard.trajectories.analytic import FigureEight, Helix, Hover
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.minsnap import MinimumSnap
from offboard.trajectories.segments import PolynomialSegment, WithTakeoff, landing_segment
from offboard.trajectories.spec import from_spec
from offboard.trajectories.waypoints import load_waypoints

__all__ = ["FigureEight", "Helix", "Hover", "MinimumSnap", "PolynomialSegment", "TrajectoryError", "WithTakeoff",
           "from_spec", "landing_segment", "load_waypoints"]
