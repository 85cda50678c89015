"""The interface every controller implements: estimate + reference in, command out.

All arrays are batch-first: a controller serves N vehicles at once (N = 1 for a single flight), so the same
object runs in-process, behind MAVLink and in Monte Carlo batches. World frame ENU (z up), body frame FLU,
quaternions (w, x, y, z) rotating body into world (see `sitl_plant.vehicle.rotations`).

A controller only ever sees the *nominal* vehicle parameters it was built with, never the plant's true ones.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np


@dataclass
class Estimate:
    """The vehicle state a controller acts on, batch-first."""

    p_enu: np.ndarray          # (N, 3) position [m]
    v_enu: np.ndarray          # (N, 3) velocity [m/s]
    a_enu: np.ndarray          # (N, 3) acceleration [m/s^2]: R f_flu - g e3 from the accelerometer's specific force
    q_enu_flu: np.ndarray      # (N, 4) attitude (w, x, y, z), body FLU -> world ENU
    omega_flu: np.ndarray      # (N, 3) body rates [rad/s]
    omega_dot_flu: np.ndarray  # (N, 3) body angular acceleration [rad/s^2] (filtered gyro derivative, or exact)

    @property
    def n(self) -> int:
        return self.p_enu.shape[0]


@dataclass
class Reference:
    """Flat outputs of the desired trajectory at one time, shared by every vehicle of a batch."""

    p_enu: np.ndarray      # (3,) [m]
    v_enu: np.ndarray      # (3,) [m/s]
    a_enu: np.ndarray      # (3,) [m/s^2]
    jerk_enu: np.ndarray   # (3,) [m/s^3]
    snap_enu: np.ndarray   # (3,) [m/s^4]
    yaw: float             # psi_d [rad], ENU (0 = body x along East, positive counter-clockwise seen from above)
    yaw_rate: float        # [rad/s]
    yaw_acc: float         # [rad/s^2]


@dataclass
class Command:
    """What a controller asks of the vehicle, batch-first.

    Actuator path: `thrust_n` and `torque_flu_nm` (mixed by the controller's nominal mixer into
    `motor_speed_cmd_rad_s`; `saturated` says the mixer had to clip). Rate path (PX4 >= 1.14 offboard):
    `q_sp_enu_flu`, `rates_sp_flu` and the same `thrust_n`.
    """

    thrust_n: np.ndarray               # (N,) collective thrust along body +z [N]
    torque_flu_nm: np.ndarray          # (N, 3) body torque [N m]
    motor_speed_cmd_rad_s: np.ndarray  # (N, 4) commanded rotor speeds u_ci [rad/s]
    saturated: np.ndarray              # (N,) bool, the mixer clipped or desaturated this command
    q_sp_enu_flu: np.ndarray           # (N, 4) desired attitude
    rates_sp_flu: np.ndarray           # (N, 3) desired body rates [rad/s]


class LoopKernel(NamedTuple):
    """What `offboard.sim.fused_loop` needs to run a controller's numba kernel itself, step after step (`Controller.
    loop_kernel`): which kernel, its live arrays (state (N, S), outputs (N, O), parameters (P,), ground hold (N,)
    bool), whether the law holds integrators on the ground (`set_ground_hold` is not the no-op), and the output
    columns of thrust, torque (3), motor speeds (4), saturated, q_sp (4), rates_sp (3)."""

    kind: str                  # "amrise" (AdaptiveMrise, Mrise) or "se3" (Se3, Se3I)
    state: np.ndarray
    out: np.ndarray
    params: np.ndarray
    held: np.ndarray
    holds_on_ground: bool
    columns: tuple[int, int, int, int, int, int]


class Controller(Protocol):
    """One class per control law; gains are a frozen dataclass, internal states are attributes.

    Every controller class inherits this protocol, so the optional features below have a default (a no-op) and
    callers call them plainly: `set_ground_hold` (integrators held while resting), `set_torque_applied` (the
    body-rate path, where the vehicle's rate loop makes the torque), `lambda_hat` (the adaptive gains the
    divergence guard watches) and the raw signal row.

    The raw signal row, for a recorder that logs every step (`offboard.logs.recorder.FlightRecorder` uses it when
    `signal_layout()` is not None, else it calls `signals()`): `signal_layout() -> (width, {key: (start, stop,
    is_flag)})`, signals()'s keys in order with their columns in a raw row of `width` values (is_flag: a 0/1
    signal, bool in signals()), and `signal_row(row)`, which copies vehicle 0's raw row into `row`. Column
    start:stop of that row holds exactly `signals()[key][0]` (flattened; flags as 0.0 / 1.0), so a recorder copies
    one row per step and slices the columns once per block. See `AdaptiveMrise`.
    """

    name: str

    def reset(self, n: int, t: float, est: Estimate, ref: Reference) -> None:
        """Initialise the internal states of n vehicles at time t [s]."""

    def update(self, t: float, est: Estimate, ref: Reference) -> Command:
        """One control step at time t [s]; the step length is t minus the previous call's t."""

    def signals(self) -> dict[str, np.ndarray]:
        """Internal signals for logging, name -> batch-first array (e.g. 'xi1', 'eta1', 'F_V', 'lambda_hat_1')."""

    def set_ground_hold(self, on_ground: np.ndarray) -> None:
        """(N,) bool: vehicles resting on the ground, from the next update. Default: nothing to hold."""

    def set_torque_applied(self, applied: bool) -> None:
        """False on the body-rate path: the vehicle's rate loop makes the torque. Default: the law ignores it."""

    def lambda_hat(self) -> dict[str, np.ndarray]:
        """The adaptive gains, signals()'s name -> batch-first array ('lambda_hat_1', ...). Default: none."""
        return {}

    def gain_values(self) -> dict[str, object]:
        """The gains it flies, by field name (numbers, flags, lists), for a run's record: what was flown, not only
        the file it came from. Default: the fields of its `gains` if that is a dataclass (every shipped
        controller's), else none known."""
        gains = getattr(self, "gains", None)
        if dataclasses.is_dataclass(gains) and not isinstance(gains, type):
            return dataclasses.asdict(gains)
        return {}

    def signal_layout(self) -> tuple[int, dict[str, tuple[int, int, bool]]] | None:
        """The raw row's width and signals()'s columns in it (class docstring). Default: None, no raw row."""
        return None

    def signal_row(self, row: np.ndarray) -> None:
        """Vehicle 0's raw signal row into `row`; only a controller with a `signal_layout` has one."""
        raise NotImplementedError(f"{type(self).__name__} has no raw signal row (signal_layout() is None)")

    def loop_kernel(self) -> LoopKernel | None:
        """Its kernel and live arrays for the fused in-process loop (offboard.sim.fused_loop; the raw row of
        `signal_layout` is then outputs, then state). The loop then never calls `update`, so a subclass that changes
        `update` must return None here. Default: None, the Python loop calls `update`."""
        return None

    def set_time(self, t: float) -> None:
        """The time [s] of the last update that a fused loop ran on the `loop_kernel` arrays."""


class Trajectory(Protocol):
    """A desired trajectory: flat outputs with analytic derivatives up to snap, yaw up to its second derivative."""

    name: str
    duration_s: float | None   # None: unbounded (periodic)

    def sample(self, t: float) -> Reference:
        """The reference at time t [s] since the start of the trajectory."""
