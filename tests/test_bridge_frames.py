"""NED/FRD <-> ENU/FLU: hand-worked cases (px4-mavlink.md section 8), consistency with rotations, round trips."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_bridge import frames

S = math.sqrt(0.5)
c15, s15 = math.cos(math.radians(15)), math.sin(math.radians(15))


def quat_rotate(q, v):
    """v rotated by unit quaternion q (w, x, y, z), written out independently of the module under test."""
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r @ np.asarray(v, dtype=float)


def yaw_of(q):
    """ZYX yaw of a body->world quaternion."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def same_rotation(q1, q2):
    return np.allclose(q1, q2, atol=1e-12) or np.allclose(q1, -np.asarray(q2), atol=1e-12)


def test_world_vectors():
    np.testing.assert_array_equal(frames.vec_ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])   # 1 m north -> y
    np.testing.assert_array_equal(frames.vec_enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.vec_ned_to_enu([0.0, 0.0, -10.0]), [0.0, 0.0, 10.0])  # 10 m up


def test_body_vectors_and_rates():
    np.testing.assert_array_equal(frames.vec_frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])   # right -> -left
    np.testing.assert_array_equal(frames.rates_frd_to_flu([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])
    np.testing.assert_array_equal(frames.rates_flu_to_frd([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])
    # PX4 thrust acts along -z FRD, which is +z FLU
    np.testing.assert_array_equal(frames.vec_frd_to_flu([0.0, 0.0, -1.0]), [0.0, 0.0, 1.0])


@pytest.mark.parametrize("q_ned_frd, q_enu_flu", [
    ((1, 0, 0, 0), (S, 0, 0, S)),                                    # level, facing north = ENU yaw +90 deg
    ((S, 0, 0, S), (1, 0, 0, 0)),                                    # facing east = ENU identity
    ((c15, s15, 0, 0), (S * c15, S * s15, S * s15, S * c15)),        # north, right wing down 30 deg = roll +30 FLU
    ((c15, 0, s15, 0), (S * c15, S * s15, -S * s15, S * c15)),       # north, nose up 30 deg = pitch -30 about left
])
def test_quaternions_hand_worked(q_ned_frd, q_enu_flu):
    assert same_rotation(frames.quat_ned_frd_to_enu_flu(q_ned_frd), q_enu_flu)
    assert same_rotation(frames.quat_enu_flu_to_ned_frd(q_enu_flu), q_ned_frd)


@pytest.mark.parametrize("yaw_ned, yaw_enu", [
    (0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (math.pi / 4, math.pi / 4),
    (-math.pi / 2, -math.pi),                    # west: pi and -pi are the same heading, wrapped to [-pi, pi)
])
def test_yaw_hand_worked(yaw_ned, yaw_enu):
    assert frames.yaw_ned_to_enu(yaw_ned) == pytest.approx(yaw_enu, abs=1e-12)
    assert isinstance(frames.yaw_ned_to_enu(yaw_ned), float)


unit_quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1).map(lambda q: np.asarray(q) / np.linalg.norm(q))
vectors = st.lists(st.floats(-100, 100), min_size=3, max_size=3).map(np.asarray)


@settings(max_examples=200, deadline=None)
@given(unit_quats, vectors)
def test_quaternion_conversion_agrees_with_the_vector_conversions(q_ned_frd, v_frd):
    """Rotating then converting equals converting then rotating: R_enu_flu (v_flu) = (R_ned_frd v_frd)_enu."""
    q_enu_flu = frames.quat_ned_frd_to_enu_flu(q_ned_frd)
    left = quat_rotate(q_enu_flu, frames.vec_frd_to_flu(v_frd))
    right = frames.vec_ned_to_enu(quat_rotate(q_ned_frd, v_frd))
    np.testing.assert_allclose(left, right, atol=1e-9)
    assert np.linalg.norm(q_enu_flu) == pytest.approx(1.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi, exclude_max=True))
def test_yaw_conversion_agrees_with_the_quaternion_conversion(yaw_ned):
    q_ned = (math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2))
    yaw_enu = yaw_of(frames.quat_ned_frd_to_enu_flu(q_ned))
    assert abs(frames.wrap_pi(frames.yaw_ned_to_enu(yaw_ned) - yaw_enu)) < 1e-9


@settings(max_examples=200, deadline=None)
@given(unit_quats, vectors, st.floats(-10, 10))
def test_round_trips_are_the_identity(q, v, yaw):
    np.testing.assert_allclose(frames.quat_enu_flu_to_ned_frd(frames.quat_ned_frd_to_enu_flu(q)), q, atol=1e-12)
    np.testing.assert_allclose(frames.vec_enu_to_ned(frames.vec_ned_to_enu(v)), v)
    np.testing.assert_allclose(frames.vec_flu_to_frd(frames.vec_frd_to_flu(v)), v)
    np.testing.assert_allclose(frames.rates_flu_to_frd(frames.rates_frd_to_flu(v)), v)
    back = frames.yaw_enu_to_ned(frames.yaw_ned_to_enu(yaw))
    assert abs(frames.wrap_pi(back - yaw)) < 1e-9


def test_batches_convert_row_by_row():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5, 3))
    q = rng.normal(size=(5, 4))
    np.testing.assert_allclose(frames.vec_ned_to_enu(v), [frames.vec_ned_to_enu(r) for r in v])
    np.testing.assert_allclose(frames.vec_frd_to_flu(v), [frames.vec_frd_to_flu(r) for r in v])
    np.testing.assert_allclose(frames.quat_ned_frd_to_enu_flu(q), [frames.quat_ned_frd_to_enu_flu(r) for r in q])
    yaws = rng.uniform(-3, 3, size=5)
    np.testing.assert_allclose(frames.yaw_ned_to_enu(yaws), [frames.yaw_ned_to_enu(y) for y in yaws])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False).filter(lambda v: v != 0.0), min_size=4, max_size=4))
def test_float_forms_are_the_array_forms_to_the_bit(values):
    """frames.*_one (the estimator's per-message path) give exactly the numbers of the array forms."""
    x, y, z, w = values
    assert frames.vec_ned_to_enu_one(x, y, z) == tuple(frames.vec_ned_to_enu((x, y, z)))
    assert frames.vec_frd_to_flu_one(x, y, z) == tuple(frames.vec_frd_to_flu((x, y, z)))
    assert frames.quat_ned_frd_to_enu_flu_one(w, x, y, z) == tuple(frames.quat_ned_frd_to_enu_flu((w, x, y, z)))
