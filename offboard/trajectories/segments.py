"""Boundary-value segments: take-off from rest onto any trajectory, landing from any state to rest.

A segment joins two full flat states, position through snap per axis (degree 9, 10 conditions) and yaw
through yaw acceleration (degree 5, 6 conditions), so it is C^4 in position and C^2 in yaw at both joints.

Duration heuristic (when not given): the shortest T on a geometric grid (0.5 s * 1.05^k, up to 120 s) such
that, sampled at 201 points, the speed stays below max(max_speed_m_s, 1.5 x the end speeds), the acceleration
below max(max_acc_m_s2, 1.5 x the end accelerations), the yaw rate below max(max_yaw_rate_rad_s, 1.5 x the end
yaw rates), and the altitude never goes below `floor_z_m` (the ground point of a take-off or landing). The
shortest T also keeps the detour small: joining a moving state from rest needs an excursion that grows with T.
When no T meets the limits (matching a large end jerk needs a large acceleration), the T that exceeds them by
the smallest factor is taken, still above the floor.
"""
from __future__ import annotations

import math

import numpy as np

from offboard.controllers.base import Reference, Trajectory
from offboard.trajectories.common import (N_DERIVATIVES, TrajectoryError, derivative_rows, eval_scaled, finite,
                                          make_reference, reference_stack, vec3)

_GRID_START_S, _GRID_GROWTH, _GRID_STOP_S, _GRID_SAMPLES = 0.5, 1.05, 120.0, 201
_END_MARGIN = 1.5          # limits never below 1.5 x what the joined states themselves need
_FLOOR_TOL_M = 1e-6        # numerical slack on the floor check


def _two_point(start: np.ndarray, end: np.ndarray, duration_s: float) -> np.ndarray:
    """Coefficients in s = t / T of the polynomials of degree 2n-1 meeting derivatives 0..n-1 at both ends.

    start, end: (n, D) derivatives d^m/dt^m; they become T^m d^m/ds^m in normalised time.
    """
    n = start.shape[0]
    scale = (duration_s ** np.arange(n, dtype=np.float64))[:, None]
    matrix = np.vstack([derivative_rows(0.0, 2 * n, n), derivative_rows(1.0, 2 * n, n)])
    return np.linalg.solve(matrix, np.vstack([start * scale, end * scale]))


class PolynomialSegment:
    """The smooth segment from one full state to another in `duration_s`; outside [0, T] it holds the end state
    it is nearest to (with its derivatives, so a segment ending at rest stays at rest)."""

    def __init__(self, start: Reference, end: Reference, duration_s: float, name: str = "segment") -> None:
        self.name = name
        self.duration_s = finite(f"{name}: duration_s", duration_s)
        if self.duration_s <= 0:
            raise TrajectoryError(f"{name}: duration_s: must be > 0, got {duration_s!r}")
        self.start, self.end = start, end
        self.coeffs_enu = _two_point(reference_stack(start), reference_stack(end), self.duration_s)  # (10, 3)
        yaw0 = np.array([[start.yaw], [start.yaw_rate], [start.yaw_acc]])
        yaw1 = np.array([[end.yaw], [end.yaw_rate], [end.yaw_acc]])
        self.yaw_coeffs = _two_point(yaw0, yaw1, self.duration_s)  # (6, 1)

    def sample(self, t: float) -> Reference:
        s = min(max(t / self.duration_s, 0.0), 1.0)
        d = eval_scaled(self.coeffs_enu, s, self.duration_s, N_DERIVATIVES)
        y = eval_scaled(self.yaw_coeffs, s, self.duration_s, 3)[:, 0]
        return make_reference(d, y[0], y[1], y[2])

    def peaks(self) -> tuple[float, float, float, float]:
        """(max speed [m/s], max acceleration [m/s^2], max |yaw rate| [rad/s], min z [m]) on 201 samples."""
        rows = derivative_rows(np.linspace(0.0, 1.0, _GRID_SAMPLES), 10, 3)  # (samples, 3, 10)
        d = rows @ self.coeffs_enu                                              # (samples, 3, 3): p, ds, dds
        p, v, a = d[:, 0], d[:, 1] / self.duration_s, d[:, 2] / self.duration_s ** 2
        yaw_rate = (rows[:, 1, :6] @ self.yaw_coeffs[:, 0]) / self.duration_s
        return (float(np.linalg.norm(v, axis=1).max()), float(np.linalg.norm(a, axis=1).max()),
                float(np.abs(yaw_rate).max()), float(p[:, 2].min()))


def shortest_segment(start: Reference, end: Reference, floor_z_m: float, max_speed_m_s: float,
                     max_acc_m_s2: float, max_yaw_rate_rad_s: float, name: str) -> PolynomialSegment:
    """The shortest segment on the duration grid within the limits, or the least excess (module docstring)."""
    v_lim = max(max_speed_m_s, _END_MARGIN * max(np.linalg.norm(start.v_enu), np.linalg.norm(end.v_enu)))
    a_lim = max(max_acc_m_s2, _END_MARGIN * max(np.linalg.norm(start.a_enu), np.linalg.norm(end.a_enu)))
    r_lim = max(max_yaw_rate_rad_s, _END_MARGIN * max(abs(start.yaw_rate), abs(end.yaw_rate)))
    best, best_excess = None, math.inf
    duration = _GRID_START_S
    while duration <= _GRID_STOP_S:
        segment = PolynomialSegment(start, end, duration, name)
        speed, acc, yaw_rate, z_min = segment.peaks()
        excess = max(speed / v_lim, acc / a_lim, yaw_rate / r_lim)
        if z_min >= floor_z_m - _FLOOR_TOL_M:
            if excess <= 1.0:
                return segment
            if excess < best_excess:
                best, best_excess = segment, excess
        duration *= _GRID_GROWTH
    if best is None:
        raise TrajectoryError(f"{name}: every duration up to {_GRID_STOP_S:g} s goes below z = {floor_z_m:g} m; "
                              "raise the trajectory above the ground or give duration_s")
    return best


def _at_rest(position_enu: np.ndarray, yaw: float) -> Reference:
    d = np.zeros((N_DERIVATIVES, 3))
    d[0] = position_enu
    return make_reference(d, yaw, 0.0, 0.0)


class WithTakeoff:
    """Rest on the ground at `start_position_enu` for `hover_s`, climb straight up, then join `trajectory`'s state
    at its t = 0 (p, v, a, jerk, snap, yaw, yaw rate, yaw acceleration all matched) and fly `trajectory`
    time-shifted.

    Vertical first, as PX4's take-off: a segment that also moves sideways asks a vehicle still on the ground to
    tilt, which it cannot do while its thrust is below its weight; the reference then runs away from it (with the
    paper's helix, 3 m sideways before lift-off) and the controller winds up. The climb ends at rest, so the two
    segments meet C^4. The climb goes CLEARANCE_M up (or to the trajectory's altitude if that is lower), and the
    join stays above JOIN_FLOOR of it. One segment straight onto the trajectory when it needs no sideways motion
    (a state at rest within SIDEWAYS_M of the start's vertical, as a vehicle set down below it estimates it), when
    it starts less than MIN_CLIMB_M above the start, or with `climb_first=False`.

    start_position_enu: default directly below the trajectory's start at z = 0. The start yaw is moved by a whole
    number of turns to the one nearest the trajectory's initial yaw, so the join turns the short way; the climb
    keeps the start yaw. `duration_s` fixes the one direct segment (with `climb_first=False` only).
    `takeoff_duration_s` = hover_s + the segments: skip it in tracking-error metrics.
    """

    MIN_CLIMB_M = 0.1       # [m] a trajectory starting lower than this above the start: one direct segment
    SIDEWAYS_M = 0.05       # [m] a trajectory starting at rest within this of the start's vertical: one segment
    CLEARANCE_M = 1.0       # [m] the straight climb: this high above the start, or to the trajectory's altitude
    JOIN_FLOOR = 0.5        # the join stays above this fraction of the climb

    def __init__(self, trajectory: Trajectory, start_position_enu=None, start_yaw: float = 0.0,
                 duration_s: float | None = None, hover_s: float = 0.5, max_speed_m_s: float = 1.5,
                 max_acc_m_s2: float = 2.0, max_yaw_rate_rad_s: float = 1.0, climb_first: bool = True) -> None:
        self.trajectory = trajectory
        self.name = f"takeoff+{trajectory.name}"
        target = trajectory.sample(0.0)
        if start_position_enu is None:
            start_position_enu = (target.p_enu[0], target.p_enu[1], 0.0)
        start_p = vec3("takeoff: start_position_enu", start_position_enu)
        start_yaw = finite("takeoff: start_yaw", start_yaw)
        turns = round((target.yaw - start_yaw) / (2.0 * math.pi))
        start = _at_rest(start_p, start_yaw + 2.0 * math.pi * turns)
        self.hover_s = finite("takeoff: hover_s", hover_s)
        if self.hover_s < 0:
            raise TrajectoryError(f"takeoff: hover_s: must be >= 0, got {hover_s!r}")
        limits = (max_speed_m_s, max_acc_m_s2, max_yaw_rate_rad_s)
        if duration_s is not None:
            if climb_first:
                raise TrajectoryError("takeoff: duration_s fixes the one direct segment; give climb_first=False")
            segments = [PolynomialSegment(start, target, duration_s, "takeoff")]
        elif climb_first and target.p_enu[2] - start_p[2] >= self.MIN_CLIMB_M and (
                np.hypot(*(target.p_enu[0:2] - start_p[0:2])) > self.SIDEWAYS_M
                or np.max(np.abs(reference_stack(target)[1:, 0:2])) > 1e-9):
            climb_z = start_p[2] + min(self.CLEARANCE_M, target.p_enu[2] - start_p[2])
            top = _at_rest(np.array([start_p[0], start_p[1], climb_z]), start.yaw)
            floor = start_p[2] + self.JOIN_FLOOR * (climb_z - start_p[2])
            # the target is off the climb's vertical or moving sideways (the condition above), so never `top`
            segments = [shortest_segment(start, top, start_p[2], *limits, "takeoff: climb"),
                        shortest_segment(top, target, floor, *limits, "takeoff: join")]
        else:
            segments = [shortest_segment(start, target, start_p[2], *limits, "takeoff")]
        self.segments = tuple(segments)
        self._starts = np.cumsum([self.hover_s] + [seg.duration_s for seg in segments])
        self.takeoff_duration_s = float(self._starts[-1])
        inner = trajectory.duration_s
        self.duration_s = None if inner is None else self.takeoff_duration_s + inner

    def sample(self, t: float) -> Reference:
        if t >= self.takeoff_duration_s:
            return self.trajectory.sample(t - self.takeoff_duration_s)
        if len(self.segments) == 1 or t < self._starts[1]:
            return self.segments[0].sample(t - self.hover_s)  # holds the rest state for t < hover_s
        return self.segments[1].sample(t - self._starts[1])


def landing_segment(from_reference: Reference, touchdown_position_enu=None, duration_s: float | None = None,
                    max_speed_m_s: float = 1.0, max_acc_m_s2: float = 2.0,
                    max_yaw_rate_rad_s: float = 1.0) -> PolynomialSegment:
    """A smooth descent from any state to rest at `touchdown_position_enu` (default: straight below, z = 0),
    keeping the yaw it reaches with its current rate stopped smoothly (final yaw = from_reference.yaw).

    It never goes below the touchdown altitude and ends exactly at rest there; for a firm contact put the
    touchdown a few centimetres below the ground. t counts from the moment `from_reference` was sampled.
    """
    if touchdown_position_enu is None:
        touchdown_position_enu = (from_reference.p_enu[0], from_reference.p_enu[1], 0.0)
    end_p = vec3("landing: touchdown_position_enu", touchdown_position_enu)
    end = _at_rest(end_p, from_reference.yaw)
    if duration_s is not None:
        return PolynomialSegment(from_reference, end, duration_s, "landing")
    return shortest_segment(from_reference, end, end_p[2], max_speed_m_s, max_acc_m_s2, max_yaw_rate_rad_s,
                            "landing")
