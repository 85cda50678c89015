"""Tracking metrics, the one implementation: `TrackingMetrics` streams them over time windows, one numba call per
control step, no time series kept. The in-process closed loop (`offboard.sim.simulate`), the MAVLink app
(`offboard.flight.core.summary.TrackLog`, on the telemetry estimate) and the scenarios all use it; it imports no plant
physics, so a flight against a real PX4 does not load them.

Per window [a, b] s (one value per vehicle): RMS and max of the position, velocity, attitude (angle between the
attitude and the controller's q_sp) and body-rate (Omega - rates_sp) errors; per run: time with the mixer
saturated [s], control effort (integral of sum u_i^2 [rad^2/s], RMS thrust [N], RMS torque norm [N m]), the
highest height [m] and the time of the first ground contact after the lift-off [s] (below). A vehicle diverges at the
first step with a NaN, a position error beyond `divergence_m` or a tilt beyond 90 deg.

Ground contact, the outcome judge's rule (`offboard.flight.core.outcome`) on the ENU height z, for a ground where
z = 0 (the plant's): lifted off once z > LIFTOFF_M; then a step with z <= GROUND_CONTACT_M while the reference is
above LIFTOFF_M is a contact (a reference that comes down to the ground is a landing, not a strike). The app
judges its own ground (where the vehicle started) with the judge; these two columns serve `offboard.sim.simulate`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from offboard.controllers.base import Command, Reference
from sitl_plant.vehicle.jit_cache import njit

DIVERGENCE_M = 10.0   # position error that counts as divergence [m]
# A flight that did not diverge but whose position RMS (over a window) is above this did not track: the failure
# threshold of `scenarios compare` (issue 25) and the default of `offboard simulate --max-rms` [m].
FAILURE_RMS_M = 0.10
# Lift-off and ground contact, one rule for the app (its divergence guard and outcome judge) and simulate; here,
# below both, because controllers import nothing of offboard.flight (docs/architecture.md, Import rules).
LIFTOFF_M = 0.2       # [m] above the ground (the app's guard: the first checked position): lifted off
# Height above the ground [m] at or below which the vehicle touches it: the plant's ground is exact (z = 0, no
# position noise); 5 cm leaves room for an estimator's drift on the ground without reaching a hover.
GROUND_CONTACT_M = 0.05


def flight_failed(diverged: bool, grounded: bool, pos_rms_m: float) -> bool:
    """The failure rule of `scenarios compare` and `scenarios sweep`: the flight diverged, never lifted off or struck
    the ground (`grounded`), or its position RMS [m] is not a number or above FAILURE_RMS_M."""
    return bool(diverged or grounded or not math.isfinite(pos_rms_m) or pos_rms_m > FAILURE_RMS_M)


class MetricsError(ValueError):
    """A metrics (or simulation) argument is wrong (one line)."""


# Columns of the streaming accumulators.
A_COUNT, A_POS, A_VEL, A_ATT, A_RATE = 0, 1, 3, 5, 7   # per window: samples, then (sum of squares, max) pairs
A_DIM = 9
R_COUNT, R_SAT, R_EFFORT, R_THRUST2, R_TORQUE2 = 0, 1, 2, 3, 4
R_HEIGHT_MAX, R_T_CONTACT = 5, 6   # highest ENU z [m] (-inf before a step); first ground contact after lift-off [s]
R_DIM = 7
C_THRUST, C_TORQUE, C_UCMD, C_SAT, C_QSP, C_RSP = 0, 1, 4, 8, 9, 13   # recorded command columns
C_DIM = 16


@njit(cache=True)
def _errors(x, pd, vd, q_sp, rates_sp, out):
    """Position [m], velocity [m/s], attitude [deg] (angle from q_sp) and body-rate [rad/s] errors of one vehicle."""
    ep = ev = er = dot = 0.0
    for k in range(3):
        ep += (x[k] - pd[k]) ** 2
        ev += (x[3 + k] - vd[k]) ** 2
        er += (x[10 + k] - rates_sp[k]) ** 2
    for k in range(4):
        dot += x[6 + k] * q_sp[k]
    out[0], out[1], out[3] = math.sqrt(ep), math.sqrt(ev), math.sqrt(er)
    out[2] = math.degrees(2.0 * math.acos(min(1.0, abs(dot))))


@njit(cache=True)
def _diverged(x, e_pos, bound):
    """NaN anywhere, position error beyond `bound` [m], or tilted beyond 90 deg (R[2, 2] < 0)."""
    for a in range(x.shape[0]):
        if not math.isfinite(x[a]):
            return True
    return not e_pos <= bound or 1.0 - 2.0 * (x[7] ** 2 + x[8] ** 2) < 0.0


@njit(cache=True)
def _observe(t, dt, x, pd, vd, yaw_d, thrust, torque, u_cmd, sat, q_sp, rates_sp, windows, acc, run, diverged,
             t_div, bound, stop, j, buf_t, buf_x, buf_ref, buf_cmd):
    """Divergence check, ground contact and streaming metrics of every vehicle at one control step (a diverged
    vehicle's metrics stop if `stop`; a contact at the step it diverges still counts); record the step at row j
    (j >= 0). Returns the number of diverged vehicles."""
    e = np.empty(4)
    count = 0
    for i in range(x.shape[0]):
        if diverged[i] and stop:
            count += 1
            continue
        r = run[i]
        z = x[i, 2]
        r[R_HEIGHT_MAX] = max(r[R_HEIGHT_MAX], z)      # a NaN z keeps the old value (max(a, nan) is a)
        if (r[R_HEIGHT_MAX] > LIFTOFF_M and z <= GROUND_CONTACT_M and pd[2] > LIFTOFF_M
                and math.isnan(r[R_T_CONTACT])):
            r[R_T_CONTACT] = t
        _errors(x[i], pd, vd, q_sp[i], rates_sp[i], e)
        if not diverged[i] and _diverged(x[i], e[0], bound):
            diverged[i], t_div[i] = True, t
        if diverged[i]:
            count += 1
            if stop:
                continue
        for w in range(windows.shape[0]):
            if windows[w, 0] - 1e-9 <= t <= windows[w, 1] + 1e-9:
                a = acc[w, i]
                a[A_COUNT] += 1.0
                for m in range(4):
                    a[1 + 2 * m] += e[m] * e[m]
                    a[2 + 2 * m] = max(a[2 + 2 * m], e[m])
        r[R_COUNT] += 1.0
        r[R_SAT] += dt if sat[i] else 0.0
        r[R_THRUST2] += thrust[i] ** 2
        for k in range(4):
            r[R_EFFORT] += dt * x[i, 13 + k] ** 2
        for k in range(3):
            r[R_TORQUE2] += torque[i, k] ** 2
    if j >= 0:     # element by element: slice copies would compile numba's shape-error text (docs/performance.md)
        buf_t[j] = t
        for k in range(3):
            buf_ref[j, k], buf_ref[j, 3 + k] = pd[k], vd[k]
        buf_ref[j, 6] = yaw_d
        for i in range(x.shape[0]):
            for k in range(x.shape[1]):
                buf_x[j, i, k] = x[i, k]
            c = buf_cmd[j, i]
            c[C_THRUST], c[C_SAT] = thrust[i], 1.0 if sat[i] else 0.0
            for k in range(3):
                c[C_TORQUE + k], c[C_RSP + k] = torque[i, k], rates_sp[i, k]
            for k in range(4):
                c[C_UCMD + k], c[C_QSP + k] = u_cmd[i, k], q_sp[i, k]
    return count


def _fmt(t: float) -> str:
    """A window bound for a label: at most two decimals, no trailing zeros."""
    return f"{t:.2f}".rstrip("0").rstrip(".")


class TrackingMetrics:
    """Streaming tracking metrics of N vehicles over time windows (module docstring), one numba call per control
    step, no time series kept.

    `observe(t, x, ref, cmd)` once per control step with the (N, 17) state x (p, v, q, Omega, rotor speeds u;
    u only enters the control effort). A vehicle diverges at the first step with a NaN, a position error beyond
    `divergence_m` or a tilt beyond 90 deg (`diverged`, `t_diverged`); with `stop_at_divergence` its metrics
    end there (in-process its state means nothing afterwards), else they go on (a real vehicle that tipped over
    is still where the telemetry says). `max_height_m` and `t_ground_contact` are the ground-contact columns (module
    docstring).
    """

    def __init__(self, n: int, windows: Sequence[tuple[float, float]], control_dt: float,
                 divergence_m: float = DIVERGENCE_M, stop_at_divergence: bool = True) -> None:
        self.windows = np.array(windows, dtype=np.float64).reshape(-1, 2)
        for a, b in self.windows:
            if not 0 <= a < b:
                raise MetricsError(f"windows: expected (start, end) with 0 <= start < end, got ({a}, {b})")
        self.dt, self.bound, self.stop = float(control_dt), float(divergence_m), bool(stop_at_divergence)
        self.acc = np.zeros((self.windows.shape[0], n, A_DIM))
        self.acc[:, :, A_POS + 1::2] = -np.inf
        self.run = np.zeros((n, R_DIM))
        self.run[:, R_HEIGHT_MAX], self.run[:, R_T_CONTACT] = -np.inf, np.nan
        self.diverged, self.t_diverged = np.zeros(n, dtype=np.bool_), np.full(n, np.nan)
        self._no_series = (np.zeros(0), np.zeros((0, n, 17)), np.zeros((0, 7)), np.zeros((0, n, C_DIM)))

    def observe(self, t: float, x: np.ndarray, ref: Reference, cmd: Command, series=None, row: int = -1) -> int:
        """One control step at time t [s]; also written to row `row` of `series` if row >= 0 (buffers `t`, `x`,
        `ref`, `cmd` with C_* columns, `offboard.sim.simulate`'s time series). Returns the number of vehicles diverged
        so far."""
        t_, x_, ref_, cmd_ = self._no_series if series is None else (series.t, series.x, series.ref, series.cmd)
        return _observe(t, self.dt, x, ref.p_enu, ref.v_enu, ref.yaw, cmd.thrust_n, cmd.torque_flu_nm,
                        cmd.motor_speed_cmd_rad_s, cmd.saturated, cmd.q_sp_enu_flu, cmd.rates_sp_flu, self.windows,
                        self.acc, self.run, self.diverged, self.t_diverged, self.bound, self.stop, row, t_, x_,
                        ref_, cmd_)

    @property
    def max_height_m(self) -> np.ndarray:
        """(N,) the highest ENU z seen [m]: the height above a ground at z = 0 (-inf before the first step)."""
        return self.run[:, R_HEIGHT_MAX].copy()

    @property
    def t_ground_contact(self) -> np.ndarray:
        """(N,) time of the first ground contact after the lift-off [s], NaN where none (module docstring)."""
        return self.run[:, R_T_CONTACT].copy()

    @staticmethod
    def label(a: float, b: float) -> str:
        """The key of window [a, b] in `results()`: "5-15 s"."""
        return f"{_fmt(a)}-{_fmt(b)} s"

    def window(self, w: int) -> dict[str, np.ndarray]:
        """Window w's metrics (pos_rms_m, pos_max_m, vel_rms_m/s, ..., rate_max_rad/s), (N,) each; NaN for a
        vehicle that never had a step in it."""
        acc = self.acc[w]
        count = acc[:, A_COUNT]
        reached = count > 0
        rows = {}
        for name, col, unit in (("pos", A_POS, "m"), ("vel", A_VEL, "m/s"), ("att", A_ATT, "deg"),
                                ("rate", A_RATE, "rad/s")):
            rows[f"{name}_rms_{unit}"] = np.where(reached, np.sqrt(acc[:, col] / np.maximum(count, 1)), np.nan)
            rows[f"{name}_max_{unit}"] = np.where(reached, acc[:, col + 1], np.nan)
        return rows

    def totals(self) -> dict[str, np.ndarray]:
        """Over every observed step: saturated_s, effort_rad2_s, thrust_rms_n, torque_rms_nm, (N,) each."""
        run = self.run
        samples = np.maximum(run[:, R_COUNT], 1)
        return {"saturated_s": run[:, R_SAT].copy(), "effort_rad2_s": run[:, R_EFFORT].copy(),
                "thrust_rms_n": np.sqrt(run[:, R_THRUST2] / samples),
                "torque_rms_nm": np.sqrt(run[:, R_TORQUE2] / samples)}

    def results(self) -> dict[str, dict[str, np.ndarray]]:
        """`SimResult.metrics`: window label -> `window()`, and "run" -> `totals()`."""
        out = {self.label(a, b): self.window(w) for w, (a, b) in enumerate(self.windows)}
        out["run"] = self.totals()
        return out
