"""Frame conversions between MAVLink/PX4 (world NED, body FRD) and this project (world ENU, body FLU).

The only place in the project where NED/FRD meets ENU/FLU (docs/architecture.md). Conventions as in PX4
`docs/en/ros/external_position_estimation.md` and mavros (see ../shared/reference/px4-mavlink.md section 8).
Quaternions are (w, x, y, z), Hamilton, body -> world.

Every function takes array_like of shape (..., 3) or (..., 4) (one vector or a batch, batch first) and returns a
float ndarray of the same shape; yaw functions take floats or arrays. Every map here is its own inverse, so each
pair of names (`a_to_b`, `b_to_a`) is one function under two names that say which way the data goes.
"""
from __future__ import annotations

import math

import numpy as np

_SQRT_HALF = math.sqrt(0.5)

# World: ENU = (y_N, x_N, -z_N) and NED = (y_E, x_E, -z_U); a row vector times this matrix does either.
_NED_ENU = np.array([[0.0, 1.0, 0.0],
                     [1.0, 0.0, 0.0],
                     [0.0, 0.0, -1.0]])
# Body: FLU = (x, -y, -z) of FRD and back (a rotation by pi about the forward axis).
_FRD_FLU = np.diag([1.0, -1.0, -1.0])
# Attitude: q_ENU<-FLU = q_ENU<-NED (x) q_NED<-FRD (x) q_FRD<-FLU with q_ENU<-NED = (0, sqrt(1/2), sqrt(1/2), 0) and
# q_FRD<-FLU = (0, 1, 0, 0). Multiplied out (and negated, which is the same rotation) this is the linear map
#   (w, x, y, z) -> sqrt(1/2) * (w + z, x + y, x - y, w - z),
# a symmetric matrix whose square is the identity, so the same map converts back.
_Q_NED_FRD_ENU_FLU = _SQRT_HALF * np.array([[1.0, 0.0, 0.0, 1.0],
                                            [0.0, 1.0, 1.0, 0.0],
                                            [0.0, 1.0, -1.0, 0.0],
                                            [1.0, 0.0, 0.0, -1.0]])


def vec_ned_to_enu(v_ned) -> np.ndarray:
    """World vector NED -> ENU: (x_N, y_E, z_D) -> (y_E, x_N, -z_D) (positions, velocities, accelerations).

    Also ENU -> NED, as `vec_enu_to_ned`: (x_E, y_N, z_U) -> (y_N, x_E, -z_U).
    """
    return np.asarray(v_ned, dtype=float) @ _NED_ENU


vec_enu_to_ned = vec_ned_to_enu


def vec_ned_to_enu_one(x: float, y: float, z: float) -> tuple[float, float, float]:
    """`vec_ned_to_enu` of one vector given as floats, as floats (a message's fields; no array overhead). The same
    numbers as the array form (a permutation and a sign), and also ENU -> NED (`vec_enu_to_ned_one`)."""
    return y, x, -z


vec_enu_to_ned_one = vec_ned_to_enu_one


def vec_frd_to_flu(v_frd) -> np.ndarray:
    """Body vector FRD -> FLU: (x, y, z) -> (x, -y, -z). Also body rates [rad/s]: (p, q, r) -> (p, -q, -r).

    The same map converts FLU -> FRD (`vec_flu_to_frd`, `rates_flu_to_frd`).
    """
    return np.asarray(v_frd, dtype=float) @ _FRD_FLU


vec_flu_to_frd = vec_frd_to_flu
rates_frd_to_flu = vec_frd_to_flu
rates_flu_to_frd = vec_frd_to_flu


def vec_frd_to_flu_one(x: float, y: float, z: float) -> tuple[float, float, float]:
    """`vec_frd_to_flu` of one vector (or body rates) given as floats, as floats; also FLU -> FRD."""
    return x, -y, -z


vec_flu_to_frd_one = vec_frd_to_flu_one


def quat_ned_frd_to_enu_flu(q_ned_frd) -> np.ndarray:
    """Attitude q_NED<-FRD -> q_ENU<-FLU: (w, x, y, z) -> sqrt(1/2) (w + z, x + y, x - y, w - z).

    E.g. PX4 level facing north, (1, 0, 0, 0), is yaw +90 deg in ENU: (sqrt(1/2), 0, 0, sqrt(1/2)).
    The same map converts q_ENU<-FLU -> q_NED<-FRD (`quat_enu_flu_to_ned_frd`). Norm and sign are kept.
    """
    return np.asarray(q_ned_frd, dtype=float) @ _Q_NED_FRD_ENU_FLU


quat_enu_flu_to_ned_frd = quat_ned_frd_to_enu_flu


def quat_ned_frd_to_enu_flu_one(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """`quat_ned_frd_to_enu_flu` of one quaternion given as floats, as floats; also ENU/FLU -> NED/FRD. Written
    as the matrix product's own sums (w h + z h, not h (w + z)), so the numbers are the array form's to the bit."""
    h = _SQRT_HALF
    return w * h + z * h, x * h + y * h, x * h - y * h, w * h - z * h


quat_enu_flu_to_ned_frd_one = quat_ned_frd_to_enu_flu_one


def yaw_ned_to_enu(yaw_ned):
    """Heading NED (from north, clockwise) -> ENU (from east, anticlockwise) [rad]: pi/2 - yaw, wrapped to [-pi, pi).

    The same map converts ENU -> NED (`yaw_enu_to_ned`). A yaw *rate* only changes sign:
    yaw_rate_enu = -yaw_rate_ned (as the z body rate does in rates_frd_to_flu).
    """
    return wrap_pi(np.pi / 2 - np.asarray(yaw_ned, dtype=float))


yaw_enu_to_ned = yaw_ned_to_enu


def wrap_pi(angle):
    """Angle wrapped to [-pi, pi) [rad]: (a + pi) mod 2 pi - pi."""
    wrapped = np.mod(np.asarray(angle, dtype=float) + np.pi, 2 * np.pi) - np.pi
    return float(wrapped) if wrapped.ndim == 0 else wrapped
