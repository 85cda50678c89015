"""Minimum-snap trajectories through waypoints (Mellinger & Kumar, ICRA 2011), solved in closed form.

Each axis is a piecewise polynomial of degree 7 per segment. The coefficients minimise the integral of squared
snap subject to: passing through every waypoint at its time, rest at both ends (v = a = jerk = 0), and
continuity of v, a, jerk and snap at the interior waypoints (as in the paper). That equality-constrained QP is
solved exactly as one KKT linear system. The optimum is in fact C^6 at interior waypoints: the Euler-Lagrange
conditions of the problem make the minimiser a degree-7 spline with continuous 4th, 5th and 6th derivatives
(already C^3 continuity would give the same optimum). The tests check that C^6 as a certificate of optimality.

Yaw is fixed (`yaw_rad`) or, when every waypoint gives one, a minimum-jerk spline (degree 5, rest at the ends)
through the waypoint yaws, taken literally (no wrapping: write 3.3 rather than -2.98 to turn the short way).
"""
from __future__ import annotations

import numpy as np

from offboard.controllers.base import Reference
from offboard.trajectories.common import (N_DERIVATIVES, TrajectoryError, derivative_rows, eval_scaled, finite,
                                          make_reference)


def _cost_matrix(order: int, n_coeffs: int) -> np.ndarray:
    """Q with c^T Q c = integral over s in [0, 1] of (d^order/ds^order sum_k c_k s^k)^2."""
    q = np.zeros((n_coeffs, n_coeffs))
    rows = derivative_rows(1.0, n_coeffs, order + 1)[order]  # the falling factorials k!/(k-order)!
    for j in range(order, n_coeffs):
        for k in range(order, n_coeffs):
            q[j, k] = rows[j] * rows[k] / (j + k - 2 * order + 1)
    return q


def min_derivative_spline(points: np.ndarray, durations_s: np.ndarray, order: int) -> np.ndarray:
    """Piecewise polynomials of degree 2 order - 1 through `points` minimising the integral of the squared
    `order`-th derivative, at rest at both ends (derivatives 1 .. order-1 zero), derivatives 1 .. order
    continuous at interior points.

    points: (M+1, D) values at the knots; durations_s: (M,) segment lengths [s], > 0.
    Returns (M, 2 order, D): per segment, coefficients in ascending powers of s = (t - t_i) / T_i.
    """
    n_seg, n_k = len(durations_s), 2 * order
    # Time in units of the mean segment: the coefficients in s do not depend on the unit, the KKT matrix
    # stays well scaled whatever the durations are.
    dur = np.asarray(durations_s, dtype=np.float64) / np.mean(durations_s)
    q = _cost_matrix(order, n_k)
    hessian = np.zeros((n_seg * n_k, n_seg * n_k))
    for i in range(n_seg):
        hessian[i * n_k:(i + 1) * n_k, i * n_k:(i + 1) * n_k] = 2.0 * q * dur[i] ** (1 - 2 * order)
    at0, at1 = derivative_rows(0.0, n_k, order + 1), derivative_rows(1.0, n_k, order + 1)
    rows, rhs = [], []

    def constrain(parts: list[tuple[int, np.ndarray]], value: np.ndarray) -> None:
        row = np.zeros(n_seg * n_k)
        for seg, coeffs in parts:
            row[seg * n_k:(seg + 1) * n_k] += coeffs
        rows.append(row)
        rhs.append(value)

    zero = np.zeros(points.shape[1])
    for i in range(n_seg):
        constrain([(i, at0[0])], points[i])
        constrain([(i, at1[0])], points[i + 1])
    for m in range(1, order):
        constrain([(0, at0[m])], zero)
        constrain([(n_seg - 1, at1[m])], zero)
    for i in range(n_seg - 1):
        for m in range(1, order + 1):
            constrain([(i, at1[m] * dur[i] ** -m), (i + 1, -at0[m] * dur[i + 1] ** -m)], zero)
    a = np.array(rows)
    kkt = np.block([[hessian, a.T], [a, np.zeros((len(rows), len(rows)))]])
    solution = np.linalg.solve(kkt, np.vstack([np.zeros((n_seg * n_k, points.shape[1])), np.array(rhs)]))
    return solution[:n_seg * n_k].reshape(n_seg, n_k, points.shape[1])


class MinimumSnap:
    """A rest-to-rest minimum-snap trajectory through waypoints; before t = 0 and after the end it holds still.

    positions_enu_m: (K, 3) waypoints [m], K >= 2. Times: either `times_s` (K,), starting at 0 and strictly
    increasing, or `average_speed_m_s`, giving each segment the time length / speed (so the whole flight has that
    average speed; the rest-to-rest ends make the first and last segments peak higher).
    """

    def __init__(self, positions_enu_m, times_s=None, *, average_speed_m_s: float | None = None,
                 yaws_rad=None, yaw_rad: float = 0.0, name: str = "minsnap") -> None:
        self.name = name
        self.positions_enu_m = np.array(positions_enu_m, dtype=np.float64)
        if self.positions_enu_m.ndim != 2 or self.positions_enu_m.shape[1] != 3:
            raise TrajectoryError(f"position_enu_m: expected (K, 3) positions, got shape {self.positions_enu_m.shape}")
        if len(self.positions_enu_m) < 2:
            raise TrajectoryError(f"waypoints: need at least 2, got {len(self.positions_enu_m)}")
        if not np.isfinite(self.positions_enu_m).all():
            raise TrajectoryError("position_enu_m: must be finite")
        self.times_s = self._allocate_times(times_s, average_speed_m_s)
        self.durations_s = np.diff(self.times_s)
        self.duration_s = float(self.times_s[-1])
        self.coeffs_enu = min_derivative_spline(self.positions_enu_m, self.durations_s, order=4)  # (M, 8, 3)
        self.yaw_rad = finite("yaw_rad", yaw_rad)
        self.yaws_rad = None    # (K,) waypoint yaws, or None for the fixed `yaw_rad`
        self.yaw_coeffs = None  # (M, 6, 1) minimum-jerk spline through `yaws_rad`
        if yaws_rad is not None:
            self.yaws_rad = np.array(yaws_rad, dtype=np.float64).reshape(-1)
            if len(self.yaws_rad) != len(self.positions_enu_m) or not np.isfinite(self.yaws_rad).all():
                raise TrajectoryError(f"yaw_rad: expected {len(self.positions_enu_m)} finite yaws, got {yaws_rad!r}")
            self.yaw_coeffs = min_derivative_spline(self.yaws_rad[:, None], self.durations_s, order=3)

    def _allocate_times(self, times_s, average_speed_m_s) -> np.ndarray:
        if (times_s is None) == (average_speed_m_s is None):
            raise TrajectoryError("time_s, average_speed_m_s: give time_s at every waypoint or average_speed_m_s")
        lengths = np.linalg.norm(np.diff(self.positions_enu_m, axis=0), axis=1)
        if times_s is None:
            speed = finite("average_speed_m_s", average_speed_m_s)
            if speed <= 0:
                raise TrajectoryError(f"average_speed_m_s: must be > 0, got {average_speed_m_s!r}")
            for i, length in enumerate(lengths):
                if length == 0:
                    raise TrajectoryError(f"waypoints[{i + 1}].position_enu_m: same as the previous waypoint; "
                                          "give time_s to stay in place")
            return np.concatenate([[0.0], np.cumsum(lengths / speed)])
        times = np.array([finite(f"waypoints[{i}].time_s", t) for i, t in enumerate(times_s)])
        if len(times) != len(self.positions_enu_m):
            raise TrajectoryError(f"time_s: expected {len(self.positions_enu_m)} times, got {len(times)}")
        if times[0] != 0:
            raise TrajectoryError(f"waypoints[0].time_s: must be 0 (times count from the start), got {times[0]!r}")
        for i in range(1, len(times)):
            if times[i] <= times[i - 1]:
                raise TrajectoryError(f"waypoints[{i}].time_s: must exceed the previous time {times[i - 1]!r}, "
                                      f"got {times[i]!r}")
        return times

    def _segment(self, t: float) -> tuple[int, float] | None:
        """(segment index, s in [0, 1]) of time t, or None outside [0, duration] (at rest)."""
        if not 0.0 <= t <= self.duration_s:
            return None
        i = min(int(np.searchsorted(self.times_s, t, side="right")) - 1, len(self.durations_s) - 1)
        return i, (t - self.times_s[i]) / self.durations_s[i]

    def sample(self, t: float) -> Reference:
        where = self._segment(t)
        if where is None:  # holding still before the start or after the end: every derivative is zero
            d = np.zeros((N_DERIVATIVES, 3))
            d[0] = self.positions_enu_m[0 if t < 0 else -1]
            yaw = self.yaw_rad if self.yaws_rad is None else self.yaws_rad[0 if t < 0 else -1]
            return make_reference(d, yaw, 0.0, 0.0)
        i, s = where
        d = eval_scaled(self.coeffs_enu[i], s, self.durations_s[i], N_DERIVATIVES)
        if self.yaw_coeffs is None:
            return make_reference(d, self.yaw_rad, 0.0, 0.0)
        y = eval_scaled(self.yaw_coeffs[i], s, self.durations_s[i], 3)[:, 0]
        return make_reference(d, y[0], y[1], y[2])

    def snap_integral(self) -> float:
        """Integral over the flight of |snap|^2 [m^2/s^7], exact: the cost the coefficients minimise."""
        q = _cost_matrix(4, 8)
        return float(sum(np.trace(c.T @ q @ c) * dur ** -7 for c, dur in zip(self.coeffs_enu, self.durations_s)))
