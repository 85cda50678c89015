"""Trajectory library (issue 3): flat outputs up to snap, yaw up to its second derivative, world ENU.

    analytic.py    hover, helix, figure eight
    minsnap.py     minimum-snap polynomials through waypoints (waypoints.py reads waypoint files)
    segments.py    polynomial segments: the take-off from where the vehicle stands, the landing
    logged.py      a PX4 log's path, re-flown
    spec.py        `kind:key=value` specs (`from_spec`), the command lines' and scenario files' one parser
    common.py      what they share (`TrajectoryError`, sampling helpers)

Every class implements `offboard.controllers.base.Trajectory`. See docs/trajectories.md. Import rule: of offboard
only `offboard.controllers.base` (and `offboard.logs.ulog` for a logged path); of the plant only
`sitl_plant.vehicle`.
"""
