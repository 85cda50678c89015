"""Waypoint files (TOML) for `MinimumSnap`; every mistake is one line `file: key: problem`.

    name = "square"            # optional, default: the file name without .toml
    average_speed_m_s = 1.0    # either this, or time_s at every waypoint
    yaw_rad = 0.0              # optional fixed yaw [rad] when no waypoint gives yaw_rad (default 0)

    [[waypoints]]
    position_enu_m = [0.0, 0.0, 2.0]
    time_s = 0.0               # optional; all waypoints or none, first 0, strictly increasing
    yaw_rad = 0.0              # optional; all waypoints or none (minimum-jerk yaw through them)
"""
from __future__ import annotations

from pathlib import Path

from offboard.trajectories.common import TrajectoryError, finite, vec3
from offboard.trajectories.minsnap import MinimumSnap
from sitl_plant.vehicle.tomlfile import read_toml

TOP_KEYS = ("name", "average_speed_m_s", "yaw_rad", "waypoints")
WAYPOINT_KEYS = ("position_enu_m", "time_s", "yaw_rad")


def _all_or_none(waypoints: list[dict], key: str) -> list[float] | None:
    present = [key in w for w in waypoints]
    if not any(present):
        return None
    if not all(present):
        i = present.index(False)
        raise TrajectoryError(f"waypoints[{i}].{key}: missing (give {key} at every waypoint or none)")
    return [finite(f"waypoints[{i}].{key}", w[key]) for i, w in enumerate(waypoints)]


def _check_keys(data: dict, known: tuple[str, ...], prefix: str) -> None:
    for key in data:
        if key not in known:
            raise TrajectoryError(f"{prefix}{key}: unknown key (known: {', '.join(known)})")


def waypoints_from_dict(data: dict, default_name: str) -> MinimumSnap:
    """Validate a mapping as read from a waypoint file; errors are `key: problem` (no file name)."""
    _check_keys(data, TOP_KEYS, "")
    if "waypoints" not in data:
        raise TrajectoryError("waypoints: missing (an array of [[waypoints]] tables)")
    waypoints = data["waypoints"]
    if not isinstance(waypoints, list) or not all(isinstance(w, dict) for w in waypoints):
        raise TrajectoryError("waypoints: expected an array of [[waypoints]] tables")
    if len(waypoints) < 2:
        raise TrajectoryError(f"waypoints: need at least 2, got {len(waypoints)}")
    for i, w in enumerate(waypoints):
        _check_keys(w, WAYPOINT_KEYS, f"waypoints[{i}].")
        if "position_enu_m" not in w:
            raise TrajectoryError(f"waypoints[{i}].position_enu_m: missing")
        if not isinstance(w["position_enu_m"], list):
            raise TrajectoryError(f"waypoints[{i}].position_enu_m: expected a list of 3 numbers, "
                                  f"got {w['position_enu_m']!r}")
    positions = [vec3(f"waypoints[{i}].position_enu_m", w["position_enu_m"]) for i, w in enumerate(waypoints)]
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise TrajectoryError(f"name: expected a non-empty string, got {name!r}")
    speed = data.get("average_speed_m_s")
    times = _all_or_none(waypoints, "time_s")
    if speed is not None and times is not None:
        raise TrajectoryError("average_speed_m_s: not with time_s at the waypoints (give one or the other)")
    return MinimumSnap(positions, times, average_speed_m_s=speed, yaws_rad=_all_or_none(waypoints, "yaw_rad"),
                       yaw_rad=data.get("yaw_rad", 0.0), name=name)


def load_waypoints(path: str | Path) -> MinimumSnap:
    """The minimum-snap trajectory of a waypoint file; `TrajectoryError` `file: key: problem` on any mistake."""
    path = Path(path)
    data, _ = read_toml(path, TrajectoryError)
    try:
        return waypoints_from_dict(data, path.stem)
    except TrajectoryError as exc:
        raise TrajectoryError(f"{path}: {exc}") from None
