"""In-process sensor models: what the controller would get from an IMU and an estimator, from the plant's state.

- position, velocity, attitude: the plant's true state (an ideal estimator);
- accelerometer: the plant's specific force f_flu (all forces but gravity, over m), optionally with white noise,
  turned into the acceleration eta_1 needs: a_enu = R f_flu - g e3 (control-law.md section 3 (b)), with the
  controller's nominal g;
- gyro: the body rates, optionally with white noise;
- angular acceleration: a dirty derivative s / (tau s + 1) of the gyro samples, as behind MAVLink where no
  message carries it (control-law.md section 3 (c)), or the plant's exact Omega_dot ("exact").

- IMU bias (optional): a residual bias per vehicle and axis drawn once (std `*_bias_std_*`) and random-walking
  (`*_bias_walk_*`), on the accelerometer's specific force and on the gyro (before the dirty derivative);
- delay (optional): the controller gets the estimate `delay_steps` samples old (control periods in-process).

Noise is off by default; when on, it is drawn from numpy's default_rng(seed), so runs repeat exactly.
`PX4_SITL_IMU` is PX4 SITL's default IMU (module constant, with its source).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from offboard.controllers.base import Estimate
from offboard.controllers.filters import dirty_derivative_step
from sitl_plant.model import IDX_W, Plant
from sitl_plant.vehicle.jit_cache import njit

OMEGA_DOT_SOURCES = ("filtered", "exact")


class SensorError(ValueError):
    """A sensor configuration value is wrong (one line)."""


@dataclass(frozen=True)
class SensorConfig:
    omega_dot: str = "filtered"          # "filtered": dirty derivative of the gyro; "exact": plant Omega_dot
    omega_dot_tau_s: float = 0.005       # dirty-derivative time constant [s]
    accel_noise_std_m_s2: float = 0.0    # white noise on each accelerometer axis [m/s^2]
    gyro_noise_std_rad_s: float = 0.0    # white noise on each gyro axis [rad/s]
    gravity_m_s2: float = 9.81           # g the estimator subtracts (nominal)
    accel_bias_std_m_s2: float = 0.0     # residual accelerometer bias at t = 0, drawn per vehicle and axis
    gyro_bias_std_rad_s: float = 0.0     # residual gyro bias at t = 0 [rad/s]
    accel_bias_walk_m_s2_per_sqrt_s: float = 0.0   # bias random walk [m/s^2 / sqrt(s)]
    gyro_bias_walk_rad_s_per_sqrt_s: float = 0.0   # [rad/s / sqrt(s)]
    delay_steps: int = 0                 # the controller sees the sample this many samples old

    def __post_init__(self) -> None:
        if self.omega_dot not in OMEGA_DOT_SOURCES:
            raise SensorError(f"sensors: omega_dot: expected one of {', '.join(OMEGA_DOT_SOURCES)}, "
                              f"got {self.omega_dot!r}")
        if not self.omega_dot_tau_s > 0:
            raise SensorError(f"sensors: omega_dot_tau_s: must be > 0, got {self.omega_dot_tau_s!r}")
        for name in ("accel_noise_std_m_s2", "gyro_noise_std_rad_s", "accel_bias_std_m_s2", "gyro_bias_std_rad_s",
                     "accel_bias_walk_m_s2_per_sqrt_s", "gyro_bias_walk_rad_s_per_sqrt_s"):
            if not getattr(self, name) >= 0:
                raise SensorError(f"sensors: {name}: must be >= 0, got {getattr(self, name)!r}")
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int) or self.delay_steps < 0:
            raise SensorError(f"sensors: delay_steps: must be an integer >= 0, got {self.delay_steps!r}")


# PX4 SITL's default IMU: PX4-SITL_gazebo-classic include/gazebo_imu_plugin.h (ADIS16448 defaults): gyro noise
# density 2 x 35 / 3600 deg/s/sqrt(Hz) = 3.394e-4 rad/s/sqrt(Hz), gyro bias random walk 2 x 4 / 3600 deg/s^2/sqrt(Hz)
# = 3.879e-5, accelerometer 4e-3 m/s^2/sqrt(Hz) and 6e-3 m/s^3/sqrt(Hz). Per sample at our 500 Hz control rate the
# white noise is density x sqrt(500 Hz). The plugin's turn-on biases (0.0087 rad/s, 0.196 m/s^2) are what PX4's
# calibration and EKF remove before HIGHRES_IMU (sitl_plant/sensors.py), so the residual starts at 0 and walks.
_PX4_RATE_HZ = 500.0
PX4_SITL_IMU = dict(gyro_noise_std_rad_s=3.394e-4 * _PX4_RATE_HZ ** 0.5,
                    accel_noise_std_m_s2=4.0e-3 * _PX4_RATE_HZ ** 0.5,
                    gyro_bias_walk_rad_s_per_sqrt_s=3.879e-5, accel_bias_walk_m_s2_per_sqrt_s=6.0e-3)


@njit(cache=True)
def _measure_kernel(x, f_flu, gravity, dt, tau, filtered, p, v, a, q, w, w_prev, wdot):
    """Copy p, v, q, Omega out of the plant state, rotate the specific force (a = R(q) f - g e3) and, if
    `filtered`, advance the dirty derivative of the gyro w (which the caller may have made noisy) into wdot."""
    for i in range(x.shape[0]):
        qw, qx, qy, qz = x[i, 6], x[i, 7], x[i, 8], x[i, 9]
        fx, fy, fz = f_flu[i, 0], f_flu[i, 1], f_flu[i, 2]
        a[i, 0] = (1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy - qw * qz) * fy + 2 * (qx * qz + qw * qy) * fz
        a[i, 1] = 2 * (qx * qy + qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy + 2 * (qy * qz - qw * qx) * fz
        a[i, 2] = (2 * (qx * qz - qw * qy) * fx + 2 * (qy * qz + qw * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz
                   - gravity)
        for k in range(3):
            p[i, k], v[i, k] = x[i, k], x[i, 3 + k]
            if filtered:
                wdot[i, k] = dirty_derivative_step(wdot[i, k], w_prev[i, k], w[i, k], dt, tau)
                w_prev[i, k] = w[i, k]
        for k in range(4):
            q[i, k] = x[i, 6 + k]


class SensorArrays(NamedTuple):
    """`Sensors.kernel_arrays()`: g [m/s^2] and the derivative's tau [s], exact Omega_dot or not, the biases and
    the previous gyro sample (N, 3), the live estimate (p, v, a, q, Omega, Omega_dot), the delay queue (d, N, 19)
    of packed estimates (those six, in that order), oldest first, and the noise `measure` draws each step, in
    its order: (kind, scale) with kind 0 accelerometer noise, 1 gyro noise, 2 and 3 their bias walks."""

    gravity: float
    tau: float
    exact: bool
    bias_a: np.ndarray
    bias_g: np.ndarray
    w_prev: np.ndarray
    live: tuple[np.ndarray, ...]
    ring: np.ndarray
    noise: list[tuple[int, float]]
    rng: np.random.Generator


class Sensors:
    """Sensor models for the N vehicles of one plant. `measure()` returns an `Estimate` whose arrays are reused:
    the next call overwrites them (copy what you keep)."""

    def __init__(self, config: SensorConfig, n: int, seed: int = 0) -> None:
        self.config = config
        self.n = n
        self._rng = np.random.default_rng(seed)
        self._w_prev = np.zeros((n, 3))   # previous gyro sample, for the dirty derivative
        z3 = np.zeros((n, 3))
        self.estimate = Estimate(p_enu=z3.copy(), v_enu=z3.copy(), a_enu=z3.copy(), q_enu_flu=np.zeros((n, 4)),
                                 omega_flu=z3.copy(), omega_dot_flu=z3.copy())
        self._accel_bias, self._gyro_bias = z3.copy(), z3.copy()   # body FLU [m/s^2], [rad/s]
        self._queue: list[Estimate] = []   # the last delay_steps samples, oldest first

    def reset(self, plant: Plant) -> Estimate:
        """First sample; the derivative filter starts at the plant's exact Omega_dot (a steady start)."""
        est, cfg = self.estimate, self.config
        if cfg.accel_bias_std_m_s2 > 0:
            self._accel_bias[:] = self._rng.normal(0.0, cfg.accel_bias_std_m_s2, (self.n, 3))
        if cfg.gyro_bias_std_rad_s > 0:
            self._gyro_bias[:] = self._rng.normal(0.0, cfg.gyro_bias_std_rad_s, (self.n, 3))
        est.omega_dot_flu[:] = plant.derivatives()[:, IDX_W]
        self._sample(plant, 0.0, False)
        self._w_prev[:] = est.omega_flu
        self._queue = [_copy(est) for _ in range(cfg.delay_steps)]
        return est

    def set_filter_state(self, w_prev_flu: np.ndarray, omega_dot_flu: np.ndarray) -> None:
        """Overwrite the dirty derivative's state: the previous gyro sample and its output, (N, 3) each [rad/s],
        [rad/s^2] (the linearisation, offboard.analysis.linearise, perturbs them)."""
        self._w_prev[:] = w_prev_flu
        self.estimate.omega_dot_flu[:] = omega_dot_flu

    @property
    def filter_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (previous gyro sample, omega_dot output), (N, 3) each."""
        return self._w_prev.copy(), self.estimate.omega_dot_flu.copy()

    @property
    def delay_queue(self) -> list[Estimate]:
        """Copies of the delayed samples (`delay_steps` of them), oldest first."""
        return [_copy(e) for e in self._queue]

    def set_delay_queue(self, estimates: list[Estimate]) -> None:
        """Overwrite the delayed samples, oldest first, `delay_steps` of them (the linearisation,
        offboard.analysis.linearise, perturbs them)."""
        if len(estimates) != len(self._queue):
            raise SensorError(f"sensors: delay queue: expected {len(self._queue)} samples, got {len(estimates)}")
        self._queue = [_copy(e) for e in estimates]

    def kernel_arrays(self, dt: float) -> SensorArrays:
        """The live arrays of the sensor model, for a loop that samples every dt [s] itself (offboard.sim.fused_loop)
        and draws the noise from `rng` in `measure`'s order (`SensorArrays.noise`)."""
        cfg, est = self.config, self.estimate
        noise = [(kind, scale) for kind, scale in enumerate((
            cfg.accel_noise_std_m_s2, cfg.gyro_noise_std_rad_s,
            cfg.accel_bias_walk_m_s2_per_sqrt_s * dt ** 0.5 if dt > 0 else 0.0,
            cfg.gyro_bias_walk_rad_s_per_sqrt_s * dt ** 0.5 if dt > 0 else 0.0)) if scale > 0]
        ring = np.array([np.concatenate([e.p_enu, e.v_enu, e.a_enu, e.q_enu_flu, e.omega_flu, e.omega_dot_flu],
                                        axis=1) for e in self._queue]).reshape(len(self._queue), self.n, 19)
        return SensorArrays(cfg.gravity_m_s2, cfg.omega_dot_tau_s, cfg.omega_dot == "exact", self._accel_bias,
                            self._gyro_bias, self._w_prev, (est.p_enu, est.v_enu, est.a_enu, est.q_enu_flu,
                                                             est.omega_flu, est.omega_dot_flu), ring, noise, self._rng)

    def measure(self, plant: Plant, dt: float) -> Estimate:
        """Sample the plant dt [s] after the previous sample."""
        exact = self.config.omega_dot == "exact"
        est = self._sample(plant, dt, not exact)
        if exact:
            est.omega_dot_flu[:] = plant.derivatives()[:, IDX_W]
        if not self._queue:
            return est
        self._queue.append(_copy(est))
        return self._queue.pop(0)

    def _sample(self, plant: Plant, dt: float, filtered: bool) -> Estimate:
        est, cfg = self.estimate, self.config
        f = plant.specific_force_flu()
        if cfg.accel_noise_std_m_s2 > 0:
            f += self._rng.normal(0.0, cfg.accel_noise_std_m_s2, f.shape)
        est.omega_flu[:] = plant.x[:, IDX_W]
        if cfg.gyro_noise_std_rad_s > 0:
            est.omega_flu += self._rng.normal(0.0, cfg.gyro_noise_std_rad_s, (self.n, 3))
        self._walk_biases(dt)
        f += self._accel_bias
        est.omega_flu += self._gyro_bias
        _measure_kernel(plant.x, f, cfg.gravity_m_s2, dt, cfg.omega_dot_tau_s, filtered, est.p_enu, est.v_enu,
                        est.a_enu, est.q_enu_flu, est.omega_flu, self._w_prev, est.omega_dot_flu)
        return est

    def _walk_biases(self, dt: float) -> None:
        cfg = self.config
        if cfg.accel_bias_walk_m_s2_per_sqrt_s > 0 and dt > 0:
            self._accel_bias += self._rng.normal(0.0, cfg.accel_bias_walk_m_s2_per_sqrt_s * dt ** 0.5, (self.n, 3))
        if cfg.gyro_bias_walk_rad_s_per_sqrt_s > 0 and dt > 0:
            self._gyro_bias += self._rng.normal(0.0, cfg.gyro_bias_walk_rad_s_per_sqrt_s * dt ** 0.5, (self.n, 3))


def _copy(est: Estimate) -> Estimate:
    return Estimate(**{name: np.array(value) for name, value in vars(est).items()})
