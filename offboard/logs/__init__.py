"""Recordings and logs: the app's rerun recorder (recorder.py), .rrd files through the rerun CLI (rrd.py), the
default viewer layout (blueprint.py), PX4 ULog in and out (ulog/).

Import rule: logs imports `offboard.controllers` (the types it records), `offboard.trajectories` and
`sitl_plant.vehicle`; never `offboard.flight`, `offboard.sim` or `offboard.cli`, and no plant physics.
"""
