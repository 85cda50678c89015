"""Trajectories from the command-line form `kind[:key=value,...]` or `minsnap:FILE`.

    helix                       the paper's helix, eq. (des_tra)
    helix:radius=2,omega=0.5    options: radius, omega, climb, yaw_amp, yaw_omega, x, y, z (centre)
    hover                       options: x, y, z (default 0, 0, 2), yaw
    figure8                     options: size_x, size_y, period, lateral_acc (sets the period), x, y, z, yaw
    minsnap:FILE                a waypoint file, see `offboard.trajectories.waypoints`
    ulog:FILE[,key=value,...]   a PX4 log's flown path, see `offboard.trajectories.logged`; options: start, end
                                (log time [s]), x, y, z (where it starts, default 0, 0, 2), knot (spline knot [s])
"""
from __future__ import annotations

import math

from offboard.controllers.base import Trajectory
from offboard.trajectories.analytic import FigureEight, Helix, Hover
from offboard.trajectories.common import TrajectoryError
from offboard.trajectories.logged import DEFAULT_START_ENU, KNOT_S, load_logged_path
from offboard.trajectories.waypoints import load_waypoints

KINDS = ("helix", "hover", "figure8", "minsnap:FILE", "ulog:FILE")

# option -> constructor argument; x, y, z always build the centre / position vector
_HELIX = {"radius": "radius_m", "omega": "omega_rad_s", "climb": "climb_rate_m_s", "yaw_amp": "yaw_amplitude_rad",
          "yaw_omega": "yaw_omega_rad_s"}
_FIGURE8 = {"size_x": "size_x_m", "size_y": "size_y_m", "period": "period_s", "yaw": "yaw",
            "lateral_acc": "lateral_acc_m_s2"}
_HOVER = {"yaw": "yaw"}
_VECTOR = ("x", "y", "z")
_ULOG = {"start": "start", "end": "end", "knot": "knot_s"}


def _options(spec: str, kind: str, text: str, known: dict[str, str]) -> dict[str, float]:
    allowed = (*known, *_VECTOR)
    values: dict[str, float] = {}
    for item in filter(None, text.split(",")):
        key, sep, raw = item.partition("=")
        key = key.strip()
        if key not in allowed:
            raise TrajectoryError(f"trajectory {spec!r}: {key}: unknown option for {kind} "
                                  f"(known: {', '.join(allowed)})")
        try:
            value = float(raw) if sep else math.nan
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise TrajectoryError(f"trajectory {spec!r}: {key}: expected key=number, got {item!r}")
        values[key] = value
    return values


def _build(kind: str, opts: dict[str, float], known: dict[str, str], default_xyz: tuple[float, float, float]):
    xyz = tuple(opts.pop(axis, default) for axis, default in zip(_VECTOR, default_xyz))
    args = {known[k]: v for k, v in opts.items()}
    if kind == "helix":
        return Helix(centre_enu=xyz, **args)
    if kind == "hover":
        return Hover(xyz, **args)
    if "lateral_acc_m_s2" in args:
        if "period_s" in args:
            raise TrajectoryError("figure8: period, lateral_acc: give one or the other")
        return FigureEight.aggressive(centre_enu=xyz, **args)
    return FigureEight(centre_enu=xyz, **args)


DEFAULT_DURATION_S = 30.0     # the trajectory phase of a flight whose trajectory has no end (helix, hover, ...)


def trajectory_duration(trajectory: Trajectory, requested_s: float | None) -> float:
    """The trajectory phase [s] to fly: `requested_s` (--duration) when given, else the trajectory's own length
    when it has one (a logged path, a waypoint file), else DEFAULT_DURATION_S."""
    if requested_s is not None:
        return requested_s
    own = trajectory.duration_s
    return own if own is not None and math.isfinite(own) else DEFAULT_DURATION_S


def from_spec(spec: str) -> Trajectory:
    """The trajectory named by `spec` (module docstring); `TrajectoryError` naming the problem otherwise."""
    kind, _, rest = spec.strip().partition(":")
    if kind == "minsnap":
        if not rest:
            raise TrajectoryError(f"trajectory {spec!r}: minsnap needs a waypoint file: minsnap:FILE")
        return load_waypoints(rest)
    if kind == "ulog":
        return _logged(spec, rest)
    table = {"helix": (_HELIX, (0.0, 0.0, 0.0)), "hover": (_HOVER, (0.0, 0.0, 2.0)),
             "figure8": (_FIGURE8, (0.0, 0.0, 2.0))}
    if kind not in table:
        raise TrajectoryError(f"trajectory {spec!r}: unknown trajectory {kind!r} (known: {', '.join(KINDS)})")
    known, default_xyz = table[kind]
    return _build(kind, _options(spec, kind, rest, known), known, default_xyz)


def _logged(spec: str, rest: str) -> Trajectory:
    file, _, options = rest.partition(",")
    if not file:
        raise TrajectoryError(f"trajectory {spec!r}: ulog needs a log file: ulog:FILE[,start=S,end=S]")
    opts = _options(spec, "ulog", options, _ULOG)
    start_enu = tuple(opts.pop(axis, default) for axis, default in zip(_VECTOR, DEFAULT_START_ENU))
    args = {_ULOG[k]: v for k, v in opts.items()}
    return load_logged_path(file, start_enu=start_enu, **{"knot_s": KNOT_S, **args})
