"""Shared pieces of the trajectory library: the error type, building a `Reference`, polynomial evaluation."""
from __future__ import annotations

import functools
import math

import numpy as np

from offboard.controllers.base import Reference

N_DERIVATIVES = 5  # position, velocity, acceleration, jerk, snap: the flat outputs a controller needs


class TrajectoryError(ValueError):
    """A trajectory definition is wrong; the message is one line, `file: key: problem` for files."""


def make_reference(derivs_enu: np.ndarray, yaw: float, yaw_rate: float, yaw_acc: float) -> Reference:
    """A `Reference` from a (5, 3) stack [p, v, a, jerk, snap] (rows are copied, so callers cannot alias)."""
    d = np.array(derivs_enu, dtype=np.float64)
    return Reference(p_enu=d[0], v_enu=d[1], a_enu=d[2], jerk_enu=d[3], snap_enu=d[4],
                     yaw=float(yaw), yaw_rate=float(yaw_rate), yaw_acc=float(yaw_acc))


def reference_stack(ref: Reference) -> np.ndarray:
    """The (5, 3) stack [p, v, a, jerk, snap] of a `Reference`."""
    return np.stack([ref.p_enu, ref.v_enu, ref.a_enu, ref.jerk_enu, ref.snap_enu]).astype(np.float64)


def finite(what: str, value: float) -> float:
    """`value` as a float, or a one-line `TrajectoryError` naming `what`."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TrajectoryError(f"{what}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise TrajectoryError(f"{what}: must be finite, got {value!r}")
    return x


def vec3(what: str, value) -> np.ndarray:
    """A finite (3,) float64 vector, or a one-line `TrajectoryError` naming `what`."""
    try:
        items = list(value)
    except TypeError:
        raise TrajectoryError(f"{what}: expected 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise TrajectoryError(f"{what}: expected 3 numbers, got {value!r}")
    return np.array([finite(f"{what}[{i}]", v) for i, v in enumerate(items)], dtype=np.float64)


@functools.cache
def _falling_factorials(n_coeffs: int, n_derivs: int) -> tuple[np.ndarray, np.ndarray]:
    """F[m, k] = k (k-1) ... (k-m+1) (zero for k < m) and the exponents E[m, k] = max(k - m, 0)."""
    k = np.arange(n_coeffs)
    factors = np.ones((n_derivs, n_coeffs))
    for m in range(1, n_derivs):
        factors[m] = factors[m - 1] * (k - m + 1)
    exponents = np.maximum(k[None, :] - np.arange(n_derivs)[:, None], 0)
    factors.setflags(write=False)
    exponents.setflags(write=False)
    return factors, exponents


def derivative_rows(s, n_coeffs: int, n_derivs: int) -> np.ndarray:
    """(..., n_derivs, n_coeffs): row m holds d^m/ds^m of [1, s, ..., s^(n_coeffs-1)] at s (scalar or array)."""
    factors, exponents = _falling_factorials(n_coeffs, n_derivs)
    return factors * np.asarray(s, dtype=np.float64)[..., None, None] ** exponents


def eval_scaled(coeffs_s: np.ndarray, s: float, duration_s: float, n_derivs: int) -> np.ndarray:
    """Derivatives d^m/dt^m, m < n_derivs, of a polynomial given in normalised time s = t / duration.

    coeffs_s: (K, D) ascending powers of s. Evaluating in s in [0, 1] keeps every power of order one, so long
    segments lose no precision; d^m/dt^m = duration^-m d^m/ds^m.
    """
    rows = derivative_rows(s, coeffs_s.shape[0], n_derivs)
    return (rows @ coeffs_s) * (duration_s ** -np.arange(n_derivs, dtype=np.float64))[:, None]
