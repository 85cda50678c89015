"""A PX4 log's flown path as a trajectory (`ulog:FILE`): vehicle_local_position smoothed by a spline fit.

Per axis (and for yaw) a penalised least-squares B-spline of degree 7 (a P-spline: uniform knots every `knot_s`,
plus a small penalty on third differences of the coefficients so that sparse or noisy stretches stay smooth);
degree 7 makes the path C^6, so position through snap are continuous, as a minimum-snap path is. numpy only:
scipy's `make_smoothing_spline` would do the fit, but scipy is not otherwise needed here and the fit is 40 lines.

The fit is converted once to one Taylor polynomial per knot interval, so `sample(t)` is a lookup and one small
matrix product. Frames: the log's NED position and FRD->NED attitude become ENU position and ENU yaw
(`mavlink_bridge.frames`); the path is shifted so that it starts at `start_enu` (default the hover point
(0, 0, 2), as the other trajectories' defaults), and yaw is kept as logged (unwrapped).
A path that asks for more than the controllers' tilt limit, or for less than a fifth of g of thrust, is refused
with the time and the value: it would not be tracked, only diverged from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavlink_bridge import frames
from offboard.controllers.base import Reference
from offboard.trajectories.analytic import STANDARD_GRAVITY_M_S2
from offboard.trajectories.common import N_DERIVATIVES, TrajectoryError, derivative_rows, make_reference
from sitl_plant.vehicle.rotations import yaw_from_quat

DEGREE = 7
KNOT_S = 0.5                 # [s] knot spacing: PX4 logs vehicle_local_position at 10-100 Hz
PENALTY = 0.05               # weight of the third-difference penalty, relative to one sample's squared error
AIRBORNE_M = 0.3             # [m] above the first sample: the default window is the part higher than this
TILT_MAX_DEG = 45.0          # the controllers' own tilt limit (MPC_TILTMAX_AIR's default, offboard/flight/core/guard.py)
THRUST_MIN_G = 0.2           # less vertical thrust acceleration than this is a free fall, which no controller flies
DEFAULT_START_ENU = (0.0, 0.0, 2.0)


def _basis(knots: np.ndarray, degree: int, x: np.ndarray) -> np.ndarray:
    """(len(x), len(knots) - degree - 1) B-spline basis values (Cox-de Boor), x inside the knot span."""
    b = ((knots[:-1][None, :] <= x[:, None]) & (x[:, None] < knots[1:][None, :])).astype(float)
    for k in range(1, degree + 1):
        left = (x[:, None] - knots[:-k - 1]) / (knots[k:-1] - knots[:-k - 1])
        right = (knots[k + 1:] - x[:, None]) / (knots[k + 1:] - knots[1:-k])
        b = left * b[:, :-1] + right * b[:, 1:]
    return b


def fit_pspline(t: np.ndarray, y: np.ndarray, t0: float, t1: float, knot_s: float = KNOT_S,
                penalty: float = PENALTY) -> np.ndarray:
    """Taylor coefficients (intervals, DEGREE + 1, columns of y) of a P-spline through (t, y) on [t0, t1]:
    row m of interval j is d^m y / dt^m / m! at t0 + j * h (h = the knot spacing that divides [t0, t1])."""
    intervals = max(1, math.ceil((t1 - t0) / knot_s))
    h = (t1 - t0) / intervals
    knots = t0 + h * np.arange(-DEGREE, intervals + DEGREE + 1)
    x = np.clip(t, t0, t1 - 1e-9 * h)
    b = _basis(knots, DEGREE, x)
    d = np.diff(np.eye(b.shape[1]), 3, axis=0)
    coeffs = np.linalg.solve(b.T @ b + penalty * d.T @ d, b.T @ y)
    starts = t0 + h * np.arange(intervals)
    out = np.empty((intervals, DEGREE + 1, y.shape[1]))
    c, kn = coeffs, knots
    for m in range(DEGREE + 1):      # the m-th derivative is a degree - m spline on the inner knots
        out[:, m] = _basis(kn, DEGREE - m, starts) @ c / math.factorial(m)
        c, kn = np.diff(c, axis=0) / h, kn[1:-1]   # uniform knots: p (c_i+1 - c_i) / (p h)
    return out


def yaw_enu_of(q_ned_frd: np.ndarray) -> np.ndarray:
    """Unwrapped ENU yaw [rad] of (n, 4) attitudes q_NED<-FRD (w, x, y, z)."""
    return np.unwrap(frames.yaw_ned_to_enu(yaw_from_quat(q_ned_frd)))


@dataclass(frozen=True)
class LoggedPath:
    """A fitted path: Taylor coefficients per interval of length `step_s`, columns x, y, z (ENU) and yaw."""

    coeffs: np.ndarray          # (intervals, DEGREE + 1, 4)
    step_s: float
    duration_s: float
    name: str
    source: str                 # file and window, for summaries
    logged_t: np.ndarray        # (n,) [s] since the path's start: the log's samples inside the window ...
    logged_p_enu: np.ndarray    # (n, 3) [m] ... shifted as the path is, to compare a flight with

    def fit_rms_m(self) -> float:
        """RMS distance between the fitted path and the logged samples it was fitted to [m]."""
        fitted = np.array([self.sample(float(t)).p_enu for t in self.logged_t])
        return float(np.sqrt(np.mean(np.sum((fitted - self.logged_p_enu) ** 2, axis=1))))

    def sample(self, t: float) -> Reference:
        s = min(max(t, 0.0), self.duration_s)
        j = min(int(s / self.step_s), len(self.coeffs) - 1)
        d = derivative_rows(s - j * self.step_s, DEGREE + 1, N_DERIVATIVES) @ self.coeffs[j]
        if t < 0.0 or t > self.duration_s:   # held still before and after the path
            d[1:] = 0.0
        return make_reference(d[:, :3], d[0, 3], d[1, 3], d[2, 3])


def _window(t: np.ndarray, up_m: np.ndarray, start: float | None, end: float | None, file: str):
    if start is None or end is None:
        above = np.flatnonzero(up_m - up_m[0] > AIRBORNE_M)
        if len(above) < 2:
            raise TrajectoryError(f"ulog:{file}: the path never rises {AIRBORNE_M} m above its first sample; "
                                  f"choose the part to fly with start=SECONDS,end=SECONDS (log time)")
        start = t[above[0]] if start is None else start
        end = t[above[-1]] if end is None else end
    if not (t[0] <= start < end <= t[-1]):
        raise TrajectoryError(f"ulog:{file}: start={start:g}, end={end:g}: must satisfy "
                              f"{t[0]:.3f} <= start < end <= {t[-1]:.3f} (log time [s])")
    return float(start), float(end)


def _check_flyable(path: LoggedPath) -> None:
    """TrajectoryError if the path needs more tilt than TILT_MAX_DEG or less thrust than THRUST_MIN_G."""
    for t in np.arange(0.0, path.duration_s, 0.01):
        a = path.sample(float(t)).a_enu + (0.0, 0.0, STANDARD_GRAVITY_M_S2)
        tilt = math.degrees(math.atan2(math.hypot(a[0], a[1]), a[2]))
        if a[2] < THRUST_MIN_G * STANDARD_GRAVITY_M_S2 or tilt > TILT_MAX_DEG:
            raise TrajectoryError(
                f"{path.source}: too aggressive to fly: at t = {t:.2f} s it needs {tilt:.0f} deg of tilt and "
                f"{a[2] / STANDARD_GRAVITY_M_S2:.2f} g of vertical thrust (limits {TILT_MAX_DEG:g} deg, "
                f"{THRUST_MIN_G:g} g); a larger knot=SECONDS smooths it more")


def load_logged_path(file: str | Path, *, start: float | None = None, end: float | None = None,
                     start_enu=DEFAULT_START_ENU, knot_s: float = KNOT_S) -> LoggedPath:
    """The path of `file`'s vehicle_local_position between log times `start` and `end` [s since the log began]
    (default: the part higher than AIRBORNE_M above its first sample), starting at `start_enu`."""
    from offboard.logs.ulog.reading import UlogError, columns, has_topic, open_ulog, topic, vector

    try:
        log = open_ulog(file, ["vehicle_local_position", "vehicle_attitude"])
        lp = topic(log, file, "vehicle_local_position")
        att = topic(log, file, "vehicle_attitude") if has_topic(log, "vehicle_attitude") else None
    except UlogError as exc:
        raise TrajectoryError(f"ulog:{exc}") from None
    t = (lp["timestamp"].astype(np.int64) - log.start_timestamp) / 1e6
    p_enu = frames.vec_ned_to_enu(columns(lp, "x", "y", "z"))
    if not np.all(np.isfinite(p_enu)) or len(t) < 2 * DEGREE:
        raise TrajectoryError(f"ulog:{file}: vehicle_local_position: {len(t)} samples, some not finite or fewer "
                              f"than {2 * DEGREE}")
    if knot_s <= 0 or not math.isfinite(knot_s):
        raise TrajectoryError(f"ulog:{file}: knot={knot_s:g}: must be a positive number of seconds")
    t0, t1 = _window(t, p_enu[:, 2], start, end, str(file))
    inside = (t >= t0) & (t <= t1)
    if att is not None:
        ta = (att["timestamp"].astype(np.int64) - log.start_timestamp) / 1e6
        yaw_t, yaw = ta, yaw_enu_of(vector(att, "q", 4))
    else:                                                 # no attitude topic: the estimator's heading
        yaw_t, yaw = t, np.unwrap(frames.yaw_ned_to_enu(lp["heading"].astype(float)))
    yaw_at_p = np.interp(t[inside], yaw_t, yaw)
    y = np.column_stack((p_enu[inside], yaw_at_p))
    coeffs = fit_pspline(t[inside], y, t0, t1, knot_s)
    shift = np.asarray(start_enu, float) - coeffs[0, 0, :3]
    coeffs[:, 0, :3] += shift
    step = (t1 - t0) / len(coeffs)
    name = f"ulog:{Path(file).name}"
    path = LoggedPath(coeffs, step, t1 - t0, name, f"{name} [{t0:.2f}, {t1:.2f}] s", t[inside] - t0,
                      p_enu[inside] + shift)
    _check_flyable(path)
    return path
