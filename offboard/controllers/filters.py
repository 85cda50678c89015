"""Filters the controllers and sensor models share (numba kernels, batch-first, scalar cores callable from kernels).

- `CommandFilter`: second-order command filter x'' = w_n^2 (u - x) - 2 zeta w_n x' (control-law.md section 3,
  "Thrust and desired attitude"): it turns the raw desired roll and pitch into smooth signals with their first
  and second derivatives, the device command-filtered backstepping uses to avoid differentiating F_V twice. A ramp
  of slope r passes with the steady lag 2 zeta / w_n (error 2 zeta r / w_n).
- `DirtyDerivative`: s / (tau s + 1) of a sampled signal (the gyro, for the angular acceleration of eta_2;
  control-law.md section 3 (c), tau ~ 5-10 ms); plain floats, because its user (the MAVLink app's estimator) feeds
  it one message of three values at a time, where a numba call costs more than the arithmetic.
"""
from __future__ import annotations

import math

import numpy as np

from sitl_plant.vehicle.jit_cache import njit


@njit(cache=True)
def second_order_step(x: float, xd: float, u: float, dt: float, wn: float, zeta: float):
    """One step of dt of the command filter with u held; returns (x, x', x'') at the end of the step.

    Classical RK4 on the 2-state linear system (local error ~ (w_n dt)^5 / 120: 3e-8 at 40 rad/s and 2 ms).
    """
    w2, c = wn * wn, 2.0 * zeta * wn
    a1, b1 = xd, w2 * (u - x) - c * xd
    x2, v2 = x + 0.5 * dt * a1, xd + 0.5 * dt * b1
    a2, b2 = v2, w2 * (u - x2) - c * v2
    x3, v3 = x + 0.5 * dt * a2, xd + 0.5 * dt * b2
    a3, b3 = v3, w2 * (u - x3) - c * v3
    x4, v4 = x + dt * a3, xd + dt * b3
    a4, b4 = v4, w2 * (u - x4) - c * v4
    x_new = x + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    xd_new = xd + dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return x_new, xd_new, w2 * (u - x_new) - c * xd_new


@njit(cache=True)
def dirty_derivative_step(y: float, x_prev: float, x: float, dt: float, tau: float) -> float:
    """s / (tau s + 1) over one sample interval, exact for an input linear between samples.

    y_k = a y_(k-1) + (1 - a)(x_k - x_(k-1)) / dt with a = exp(-dt / tau): the slope of the last interval, low-passed
    without the extra half-sample delay of backward Euler and stable for any dt / tau (Tustin rings if tau < dt/2).
    """
    if dt <= 0.0:
        return y
    a = math.exp(-dt / tau)
    return a * y + (1.0 - a) * (x - x_prev) / dt


@njit(cache=True)
def _command_filter_batch(state: np.ndarray, u: np.ndarray, dt: float, wn: float, zeta: float,
                          out: np.ndarray) -> None:
    for i in range(u.shape[0]):
        for j in range(u.shape[1]):
            x, xd, xdd = second_order_step(state[i, j, 0], state[i, j, 1], u[i, j], dt, wn, zeta)
            state[i, j, 0], state[i, j, 1] = x, xd
            out[i, j, 0], out[i, j, 1], out[i, j, 2] = x, xd, xdd


class CommandFilter:
    """N x M independent second-order command filters (natural frequency [rad/s], damping ratio)."""

    def __init__(self, n: int, m: int, omega_n_rad_s: float, zeta: float) -> None:
        if not (omega_n_rad_s > 0 and zeta > 0):
            raise ValueError(f"command filter: omega_n_rad_s and zeta must be > 0, got {omega_n_rad_s}, {zeta}")
        self.omega_n, self.zeta = float(omega_n_rad_s), float(zeta)
        self.state = np.zeros((n, m, 2))   # (value, rate) per channel

    def reset(self, value: np.ndarray, rate: np.ndarray | None = None) -> None:
        self.state[..., 0] = value
        self.state[..., 1] = 0.0 if rate is None else rate

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold u (N, M) for dt [s]; returns (N, M, 3): value, first and second derivative."""
        out = np.empty(self.state.shape[:2] + (3,))
        _command_filter_batch(self.state, np.ascontiguousarray(u, dtype=np.float64), float(dt), self.omega_n,
                              self.zeta, out)
        return out


class DirtyDerivative:
    """M filtered derivatives s / (tau s + 1) of sampled signals, tau [s], in plain floats: `dirty_derivative_step`'s
    own Python (the kernel's arithmetic, so the kernel's numbers). `y` is the derivative (a list of M floats)."""

    _step = staticmethod(dirty_derivative_step.py_func)

    def __init__(self, m: int, tau_s: float) -> None:
        if not tau_s > 0:
            raise ValueError(f"dirty derivative: tau_s must be > 0, got {tau_s}")
        self.tau = float(tau_s)
        self.x_prev = [0.0] * m
        self.y = [0.0] * m

    def reset(self, x0, y0=None) -> None:
        """Start from the sample x0 (M values) with derivative y0 (default 0)."""
        self.x_prev = [float(v) for v in x0]
        self.y = [0.0] * len(self.x_prev) if y0 is None else [float(v) for v in y0]

    def step(self, x, dt: float) -> list[float]:
        """Feed the new sample x (M values) taken dt [s] after the previous one; returns the derivative."""
        step, tau, y, xp = self._step, self.tau, self.y, self.x_prev
        self.y = [step(y[k], xp[k], x[k], dt, tau) for k in range(len(y))]
        self.x_prev = [float(v) for v in x]
        return self.y
