"""Rotation helpers shared by the plant and the controllers (pure, no I/O, numba-compiled).

Conventions, used everywhere in the project:
- quaternions are (w, x, y, z), Hamilton product, unit norm; `q` rotates body vectors into the world frame
  (v_world = R(q) v_body). In-process the world is ENU (z up) and the body FLU; MAVLink frames (NED/FRD) are
  converted only in `mavlink_bridge.frames`.
- Euler angles are ZYX (yaw psi, pitch theta, roll phi): R = Rz(psi) Ry(theta) Rx(phi), as in the paper's (R1)
  with its typo fixed (control-law.md section 3, item 1).

Every function takes and returns float64 numpy arrays and works both from Python and inside numba kernels, but
`yaw_from_quat`, the vectorised yaw of a batch (Python only; kernels use `yaw_from_quat_one`).
"""
from __future__ import annotations

import math

import numpy as np

from sitl_plant.vehicle.jit_cache import njit


@njit(cache=True)
def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """R(q), 3x3, body -> world."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[0, 1] = 2.0 * (x * y - w * z)
    r[0, 2] = 2.0 * (x * z + w * y)
    r[1, 0] = 2.0 * (x * y + w * z)
    r[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[1, 2] = 2.0 * (y * z - w * x)
    r[2, 0] = 2.0 * (x * z - w * y)
    r[2, 1] = 2.0 * (y * z + w * x)
    r[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


@njit(cache=True)
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a (x) b."""
    out = np.empty(4)
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]
    return out


@njit(cache=True)
def quat_conjugate(q: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    out[0] = q[0]
    out[1] = -q[1]
    out[2] = -q[2]
    out[3] = -q[3]
    return out


@njit(cache=True)
def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) v."""
    return quat_to_rotmat(q) @ v


@njit(cache=True)
def quat_from_euler_wxyz(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """`quat_from_euler` as a tuple (w, x, y, z): kernels that call it per vehicle step allocate no array."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


@njit(cache=True)
def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) [rad]."""
    q = np.empty(4)
    q[0], q[1], q[2], q[3] = quat_from_euler_wxyz(roll, pitch, yaw)
    return q


@njit(cache=True)
def euler_from_quat_rpy(q: np.ndarray) -> tuple[float, float, float]:
    """`euler_from_quat` as a tuple (roll, pitch, yaw): no array allocated, for kernels."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = 2.0 * (w * y - z * x)
    return (math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)), math.asin(min(1.0, max(-1.0, s))),
            math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


@njit(cache=True)
def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) [rad] of the ZYX decomposition; pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi]."""
    out = np.empty(3)
    out[0], out[1], out[2] = euler_from_quat_rpy(q)
    return out


@njit(cache=True)
def yaw_from_quat_one(q: np.ndarray) -> float:
    """`yaw_from_quat` of one quaternion (4,), for kernels: the same expression, so the same bits."""
    return math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """Yaw psi [rad] of the ZYX decomposition of (..., 4) quaternions (w, x, y, z): (...,) values in (-pi, pi]."""
    q = np.asarray(q, dtype=np.float64)
    return np.arctan2(2.0 * (q[..., 0] * q[..., 3] + q[..., 1] * q[..., 2]),
                      1.0 - 2.0 * (q[..., 2] ** 2 + q[..., 3] ** 2))


@njit(cache=True)
def euler_rate_matrix_inv(roll: float, pitch: float) -> np.ndarray:
    """W^-1(phi, theta): body rates = W^-1 @ Euler-angle rates."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    m = np.empty((3, 3))
    m[0, 0], m[0, 1], m[0, 2] = 1.0, 0.0, -sp
    m[1, 0], m[1, 1], m[1, 2] = 0.0, cr, sr * cp
    m[2, 0], m[2, 1], m[2, 2] = 0.0, -sr, cr * cp
    return m


@njit(cache=True)
def wrap_pi(angle: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def quat_from_rotmat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method: branch on the largest diagonal term)."""
    q = np.empty(4)
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q[0], q[1], q[2], q[3] = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q[0], q[1], q[2], q[3] = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q[0], q[1], q[2], q[3] = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q[0], q[1], q[2], q[3] = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if q[0] < 0.0:
        for i in range(4):
            q[i] = -q[i]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n
    return q


# --- batch forms (numpy, over any leading shape): logs, recordings and result tables ----------------------------
def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3) roll, pitch, yaw [rad] (ZYX); `euler_from_quat` batched.
    Written into one preallocated array, not stacked: np.stack's fixed cost dominated at N = 1."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3,))
    out[..., 0] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    out[..., 1] = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    out[..., 2] = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return out


def rotmats(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) R(q), body -> world; `quat_to_rotmat` batched (the same
    expressions, so the same bits). Written into one preallocated array, not stacked: half the time of the nine
    np.stack calls it replaced at N = 1 (49.6 -> 25.3 us on numpy 2.4, docs/performance.md)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - w * z)
    r[..., 0, 2] = 2.0 * (x * z + w * y)
    r[..., 1, 0] = 2.0 * (x * y + w * z)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - w * x)
    r[..., 2, 0] = 2.0 * (x * z - w * y)
    r[..., 2, 1] = 2.0 * (y * z + w * x)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def quats_from_rotmats(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w >= 0); `quat_from_rotmat` batched (Shepperd's
    method per row: the trace branch if it is positive, else the largest diagonal term's; ties may pick another
    equally valid branch, so equal to rounding, not to the bit)."""
    r = np.asarray(r, dtype=np.float64)
    d0, d1, d2 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    branch = np.argmax(np.stack([np.where(d0 + d1 + d2 > 0.0, np.inf, -np.inf), d0, d1, d2], axis=1), axis=1)
    s = 2.0 * np.sqrt(np.maximum(1.0 + np.choose(branch, (d0 + d1 + d2, d0 - d1 - d2, d1 - d0 - d2,
                                                              d2 - d0 - d1)), 1e-300))
    a, b, c = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
    e, f, g = r[:, 0, 1] + r[:, 1, 0], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1]
    q = np.stack([np.choose(branch, (0.25 * s, a / s, b / s, c / s)),
                  np.choose(branch, (a / s, 0.25 * s, e / s, f / s)),
                  np.choose(branch, (b / s, e / s, 0.25 * s, g / s)),
                  np.choose(branch, (c / s, f / s, g / s, 0.25 * s))], axis=1)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q / np.sqrt(np.einsum("ni,ni->n", q, q))[:, None]
