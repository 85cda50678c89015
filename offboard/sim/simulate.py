"""The in-process closed loop: plant, sensor models and a controller in one process, with tracking metrics.

`simulate()` steps N vehicles (one `Plant` of N, one controller of N; N = 1 for a single flight) through a
trajectory: every control period it samples the sensors, runs one controller update, and holds the motor command
(zero-order hold) for control_dt / physics_dt plant steps. A vehicle that diverges (NaN, position error beyond
`divergence_m`, attitude beyond 90 deg) is flagged with its time; the run stops early, without raising, once all
have diverged. From the ground (start "ground"), a vehicle that never lifted off (never above LIFTOFF_M) or that came
back to the ground (GROUND_CONTACT_M) while its reference was in the air is `grounded`, the MAVLink app's outcome
rule (`offboard.controllers.metrics`, ground contact).

Metrics per window [a, b] s (rows of `SimResult.metrics`, one value per vehicle): RMS and max of the position,
velocity, attitude (angle between the attitude and the controller's q_sp) and body-rate (Omega - rates_sp) errors;
per run: time with the mixer saturated [s], control effort (integral of sum u_i^2 [rad^2/s], RMS thrust [N], RMS
torque norm [N m]). `offboard.controllers.metrics.TrackingMetrics` computes them as the run goes (also for the MAVLink app
and the scenarios).
"""
from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from offboard.controllers import amrise, filters, se3
from offboard.controllers.amrise import thrust_attitude
from offboard.controllers.base import Controller, Reference, Trajectory
from offboard.controllers.metrics import (C_DIM, C_QSP, C_RSP, C_SAT,  # a simulation argument is wrong (one line)
                                          C_THRUST, C_TORQUE, C_UCMD, DIVERGENCE_M, LIFTOFF_M,
                                          MetricsError as SimulationError, TrackingMetrics)
from offboard.sim import fused_loop, sensors
from offboard.sim.sensors import SensorConfig, Sensors
from offboard.trajectories.segments import WithTakeoff
from sitl_plant import model
from sitl_plant.disturbances import Disturbance
from sitl_plant.model import Plant, hover_state, resting_state
from sitl_plant.vehicle import rotations
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.rotations import euler_rate_matrix_inv, euler_zyx, quat_from_euler

STARTS = ("on_trajectory", "ground")
# The longest run simulate() accepts: the time series are preallocated (at 2 ms and record_every 1, about 0.6 GB
# per vehicle for an hour), so an absurd duration is a one-line error, not a MemoryError.
MAX_DURATION_S = 3600.0
DEFAULT_WINDOWS = ((5.0, 15.0), (15.0, 30.0))
# The loop's numba kernels (the fused loop's take in both controller kernels it calls): `offboard simulate` and
# `scenarios sweep` announce a cold cache of these (sitl_plant.vehicle.jit, docs/performance.md).
KERNEL_MODULES = (sys.modules[__name__], fused_loop, amrise, se3, sensors, filters, model, rotations)
_FD_S = 1e-4          # finite-difference step for the start state's attitude rates [s]


@dataclass
class SimResult:
    """Time series (first axis: every `record_every`-th control step run, K) and metrics of a run of N vehicles."""

    t: np.ndarray              # (K,) [s]
    x: np.ndarray              # (K, N, 17) plant state: p, v, q, Omega, motor speeds u
    p_d: np.ndarray            # (K, 3) reference position [m]
    v_d: np.ndarray            # (K, 3) [m/s]
    yaw_d: np.ndarray          # (K,) [rad]
    thrust_n: np.ndarray       # (K, N) commanded collective thrust [N]
    torque_flu_nm: np.ndarray  # (K, N, 3)
    u_cmd_rad_s: np.ndarray    # (K, N, 4) commanded motor speeds
    saturated: np.ndarray      # (K, N) bool
    q_sp: np.ndarray           # (K, N, 4)
    rates_sp: np.ndarray       # (K, N, 3)
    signals_t: np.ndarray      # (J,) times of the controller signals [s]
    signals: dict[str, np.ndarray]   # name -> (J, N, ...)
    diverged: np.ndarray       # (N,) bool
    t_diverged: np.ndarray     # (N,) [s], nan if not diverged
    control_dt: float
    metrics: dict[str, dict[str, np.ndarray]]   # window label (and "run") -> metric name -> (N,)
    max_height_m: np.ndarray   # (N,) highest ENU z [m] (the plant's ground is z = 0), up to a divergence (included)
    # From the ground only (an on_trajectory start has no ground in the plant: all False / NaN):
    never_lifted: np.ndarray       # (N,) bool: never above LIFTOFF_M
    t_ground_contact: np.ndarray   # (N,) [s] first ground contact after the lift-off, reference in the air; NaN: none
    grounded: np.ndarray           # (N,) bool: never_lifted or a ground contact

    @property
    def p(self) -> np.ndarray:
        return self.x[:, :, 0:3]

    @property
    def v(self) -> np.ndarray:
        return self.x[:, :, 3:6]

    @property
    def omega(self) -> np.ndarray:
        return self.x[:, :, 10:13]

    @property
    def euler(self) -> np.ndarray:
        """(K, N, 3) roll, pitch, yaw [rad] (ZYX)."""
        return euler_zyx(self.x[:, :, 6:10])

    def table(self) -> str:
        """The metrics as a text table, one row per window and metric, one column per vehicle (or the batch
        median / max when N > 3)."""
        n = self.diverged.shape[0]
        per_vehicle = n <= 3
        cols = [f"vehicle {i}" for i in range(n)] if per_vehicle else ["median", "max"]
        lines = [f"{'window':<14} {'metric':<22} " + " ".join(f"{c:>12}" for c in cols)]
        for label, rows in self.metrics.items():
            for name, values in rows.items():
                cells = values if per_vehicle else [np.nanmedian(values), np.nanmax(values)]
                lines.append(f"{label:<14} {name:<22} " + " ".join(f"{c:>12.4g}" for c in cells))
        for i in np.flatnonzero(self.diverged)[:10]:
            lines.append(f"vehicle {i} DIVERGED at t = {self.t_diverged[i]:.3f} s")
        if self.diverged.sum() > 10:
            lines.append(f"... {self.diverged.sum()} of {n} vehicles diverged")
        for i in np.flatnonzero(self.grounded)[:10]:
            if self.never_lifted[i]:
                lines.append(f"vehicle {i} NEVER LIFTED OFF (highest {max(self.max_height_m[i], 0.0):.2f} m)")
            else:
                lines.append(f"vehicle {i} STRUCK THE GROUND at t = {self.t_ground_contact[i]:.3f} s")
        if self.grounded.sum() > 10:
            lines.append(f"... {self.grounded.sum()} of {n} vehicles never lifted off or struck the ground")
        return "\n".join(lines)


def _ground_outcome(metrics: TrackingMetrics, ground: bool) -> dict[str, np.ndarray]:
    """SimResult's max_height_m, never_lifted, t_ground_contact and grounded from the run's metrics; `ground`: the
    run started on the ground."""
    height, contact = metrics.max_height_m, metrics.t_ground_contact
    never = height <= LIFTOFF_M if ground else np.zeros(height.shape, dtype=np.bool_)
    if not ground:
        contact = np.full(height.shape, np.nan)
    return {"max_height_m": height, "never_lifted": never, "t_ground_contact": contact,
            "grounded": never | np.isfinite(contact)}


def initial_state(params: list[VehicleParams], ref: Reference, start: str) -> np.ndarray:
    """(N, 17) start states. "on_trajectory": on the flat state of the reference at t = 0 (control-law.md
    section 4, "start on the trajectory"): p_d, v_d, yaw_d, the attitude whose thrust gives a_d (with the vehicle's
    drag), body rates from the reference jerk and yaw rate, every motor at the speed of that thrust. "ground": at
    rest on the ground below p_d(0), level at yaw_d(0), motors stopped."""
    n = len(params)
    if start == "ground":
        return resting_state(n, (ref.p_enu[0], ref.p_enu[1], 0.0), ref.yaw)
    x = hover_state(params, n, tuple(ref.p_enu), ref.yaw, tuple(ref.v_enu))
    for i, prm in enumerate(params):
        g = np.array([0.0, 0.0, prm.gravity_m_s2])
        acc = g + ref.a_enu + np.asarray(prm.drag_n_per_m_s) * ref.v_enu / prm.mass_kg   # thrust / m, world
        now = thrust_attitude(*acc, ref.yaw, math.inf, 0.0)
        ahead = thrust_attitude(*(acc + _FD_S * ref.jerk_enu), ref.yaw + _FD_S * ref.yaw_rate, math.inf, 0.0)
        phi, theta = now[4], now[5]
        euler_rates = np.array([(ahead[4] - phi) / _FD_S, (ahead[5] - theta) / _FD_S, ref.yaw_rate])
        x[i, 6:10] = quat_from_euler(phi, theta, ref.yaw)
        x[i, 10:13] = euler_rate_matrix_inv(phi, theta) @ euler_rates
        x[i, 13:17] = math.sqrt(prm.mass_kg * now[3] / (4.0 * prm.thrust_coeff_n_s2_per_rad2))
    return x


def simulate(controller: Controller, trajectory: Trajectory, *, true_params: VehicleParams | Sequence[VehicleParams],
             duration_s: float = 30.0, physics_dt: float = 1e-3, control_dt: float = 2e-3,
             disturbance: Disturbance | Sequence[Disturbance] | None = None, sensors: SensorConfig = SensorConfig(),
             n: int = 1, start: str = "on_trajectory", windows: Sequence[tuple[float, float]] = DEFAULT_WINDOWS,
             seed: int = 0, divergence_m: float = DIVERGENCE_M, record_every: int = 1,
             signals_every: int = 10, motor_effectiveness=None, motor_fault_t0_s: float = 0.0,
             fused: bool = True, threads: int = 1) -> SimResult:
    """Run the closed loop; `true_params` is one parameter set for all n vehicles or one per vehicle.

    `motor_effectiveness` (4,) or (n, 4) scales each rotor's thrust and drag torque from `motor_fault_t0_s` [s] on
    (an actuator fault, sitl_plant.model.Plant); None: healthy motors.

    start "on_trajectory": on the reference's flat state at t = 0, ground off; "ground": at rest on the ground,
    ground on, flying `WithTakeoff(trajectory)` unless it already is one (window times count from the rest on the
    ground; the takeoff lasts `takeoff_duration_s`). Metrics use every control step; the time series
    keep every `record_every`-th step and the controller signals every `signals_every`-th (0: none, for batches).

    `fused`: run a controller with a `loop_kernel` (adaptive MRISE, MRISE, SE(3), SE(3)+I) in one numba kernel per
    chunk of steps (offboard.sim.fused_loop; the same numbers to the bit, several times faster); False, or any other
    controller (the PX4 cascade): the Python loop below. `threads`
    > 1 runs a fused batch that keeps no time series (record_every = signals_every = 0) on that many threads, a
    part of the vehicles each (the same metrics to the bit; `fused_loop.run`).
    """
    plist = list(true_params) if isinstance(true_params, Sequence) else [true_params] * n
    n_sub = _check_args(duration_s, physics_dt, control_dt, start, record_every, signals_every, plist, threads)
    n = len(plist)
    metrics = TrackingMetrics(n, windows, control_dt, divergence_m)
    steps = int(round(duration_s / control_dt))
    if start == "ground" and not isinstance(trajectory, WithTakeoff):
        trajectory = WithTakeoff(trajectory)
    ref = trajectory.sample(0.0)
    plant = Plant(plist, dt=physics_dt, disturbance=disturbance, x0=initial_state(plist, ref, start),
                  ground=start == "ground", motor_effectiveness=motor_effectiveness, motor_fault_t0_s=motor_fault_t0_s)
    sens = Sensors(sensors, n, seed)
    est = sens.reset(plant)
    controller.reset(n, 0.0, est, ref)
    series = _Series(steps, n, record_every)
    if fused and fused_loop.supports(controller):
        fused_loop.run(controller, trajectory, plant, sens, metrics, series, steps, control_dt, n_sub,
                       start == "ground", signals_every, ref, threads)
        return series.result(metrics, start == "ground")
    # The ground hold (a no-op for laws without integrators) from the plant's contact state, as the MAVLink app
    # feeds it from the landed state.
    hold = controller.set_ground_hold if start == "ground" else None
    for k in range(steps + 1):
        t = k * control_dt
        if k > 0:
            ref = trajectory.sample(t)
            est = sens.measure(plant, control_dt)
        if hold is not None:
            hold(plant.on_ground())
        cmd = controller.update(t, est, ref)
        if metrics.observe(t, plant.x, ref, cmd, series, series.row(k)) == n:
            break
        if signals_every and k % signals_every == 0:
            series.record_signals(t, controller.signals())
        if k < steps:
            plant.step(cmd.motor_speed_cmd_rad_s, n_sub)
    return series.result(metrics, start == "ground")


def _check_args(duration_s, physics_dt, control_dt, start, record_every, signals_every, plist, threads) -> int:
    if start not in STARTS:
        raise SimulationError(f"start: expected one of {', '.join(STARTS)}, got {start!r}")
    if not plist:
        raise SimulationError("n: need at least one vehicle")
    for name, value in (("duration_s", duration_s), ("physics_dt", physics_dt), ("control_dt", control_dt)):
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise SimulationError(f"{name}: must be a positive number of seconds, got {value!r}")
    if duration_s > MAX_DURATION_S:
        raise SimulationError(f"duration_s: at most {MAX_DURATION_S:g} s, got {duration_s!r}")
    n_sub = int(round(control_dt / physics_dt))
    if n_sub < 1 or abs(n_sub * physics_dt - control_dt) > 1e-9 * control_dt:
        raise SimulationError(f"control_dt: must be a whole multiple of physics_dt = {physics_dt} s, "
                              f"got {control_dt}")
    for name, value in (("record_every", record_every), ("signals_every", signals_every)):
        if not (isinstance(value, int) and value >= 0):
            raise SimulationError(f"{name}: must be an integer >= 0, got {value!r}")
    if isinstance(threads, bool) or not (isinstance(threads, int) and threads >= 1):
        raise SimulationError(f"threads: must be an integer >= 1, got {threads!r}")
    return n_sub


class _Series:
    """The time series of every `record_every`-th control step (rows preallocated) and the controller signals."""

    def __init__(self, steps: int, n: int, record_every: int) -> None:
        self.every = record_every
        rows = steps // record_every + 1 if record_every else 0
        self.t, self.x = np.zeros(rows), np.zeros((rows, n, 17))
        self.ref, self.cmd = np.zeros((rows, 7)), np.zeros((rows, n, C_DIM))
        self.rows = 0
        self.sig_t: list[float] = []
        self.sig: list[dict[str, np.ndarray]] = []
        self._raw: tuple[np.ndarray, dict[str, tuple[int, int, bool]]] | None = None

    def row(self, k: int) -> int:
        """The row of control step k, or -1 if it is not kept."""
        if not self.every or k % self.every:
            return -1
        self.rows = k // self.every + 1
        return self.rows - 1

    def record_signals(self, t: float, signals: dict[str, np.ndarray]) -> None:
        self.sig_t.append(t)
        self.sig.append(signals)

    def buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The preallocated rows (t, x, reference, command) that `TrackingMetrics.observe` writes."""
        return self.t, self.x, self.ref, self.cmd

    def set_signals(self, t: np.ndarray, raw: np.ndarray, controller: Controller) -> None:
        """The signals as J raw rows (J, N, width) of `controller.signal_layout()`, instead of J record_signals."""
        self.sig_t = list(t)
        self._raw = (raw, controller.signal_layout()[1])

    def _signals(self) -> dict[str, np.ndarray]:
        """name -> (J, N, ...), stacked from record_signals or sliced from set_signals's raw rows."""
        if self._raw is None:
            names = self.sig[0].keys() if self.sig else ()
            return {name: np.stack([s[name] for s in self.sig]) for name in names}
        raw, layout = self._raw
        if not len(raw):
            return {}
        out = {}
        for name, (a, b, flag) in layout.items():
            x = raw[:, :, a] if b - a == 1 else raw[:, :, a:b].copy()
            out[name] = x != 0.0 if flag else x
        return out

    def result(self, metrics: TrackingMetrics, ground: bool) -> SimResult:
        k, c = self.rows, self.cmd[:self.rows]
        return SimResult(t=self.t[:k], x=self.x[:k], p_d=self.ref[:k, 0:3], v_d=self.ref[:k, 3:6],
                         yaw_d=self.ref[:k, 6], thrust_n=c[:, :, C_THRUST], torque_flu_nm=c[:, :, C_TORQUE:C_TORQUE + 3],
                         u_cmd_rad_s=c[:, :, C_UCMD:C_UCMD + 4], saturated=c[:, :, C_SAT] != 0.0,
                         q_sp=c[:, :, C_QSP:C_QSP + 4], rates_sp=c[:, :, C_RSP:C_RSP + 3],
                         signals_t=np.array(self.sig_t), signals=self._signals(),
                         diverged=metrics.diverged, t_diverged=metrics.t_diverged, control_dt=metrics.dt,
                         metrics=metrics.results(), **_ground_outcome(metrics, ground))
