"""The offboard app's estimator: ODOMETRY + HIGHRES_IMU (MAVLink frames) -> Estimate (ENU / FLU)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mavlink_bridge import frames, mavlink, messages
from offboard.flight.core.estimator import Estimator
from sitl_plant.vehicle.rotations import quat_from_euler, quat_to_rotmat

G = 9.81


def odometry(t_us, p_ned=(1.0, 2.0, -3.0), q_ned_frd=(1.0, 0.0, 0.0, 0.0), v=(0.5, -0.25, 0.1), rates=(0.1, 0.2, 0.3),
             child=mavlink.MAV_FRAME_LOCAL_NED):
    return messages.odometry(time_usec=t_us, position_ned=p_ned, q_ned_frd=q_ned_frd, velocity_ned=v, rates_frd=rates,
                             child_frame_id=child)


def imu(t_us, acc_frd=(0.0, 0.0, -G), gyro_frd=(0.0, 0.0, 0.0)):
    return messages.highres_imu(time_usec=t_us, acc_frd=acc_frd, gyro_frd=gyro_frd)


def test_odometry_is_converted_to_enu_flu():
    est = Estimator(G)
    assert est.on_odometry(odometry(1000), now_s=5.0)
    e = est.estimate
    np.testing.assert_allclose(e.p_enu[0], [2.0, 1.0, 3.0])          # (y_N, x_N, -z_D)
    np.testing.assert_allclose(e.v_enu[0], [-0.25, 0.5, -0.1])
    np.testing.assert_allclose(e.omega_flu[0], [0.1, -0.2, -0.3])    # (p, -q, -r)
    # PX4 level facing north is yaw +90 deg in ENU
    np.testing.assert_allclose(e.q_enu_flu[0], [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-12)
    assert est.odometry_time_usec == 1000 and est.odometry_age_s(5.25) == pytest.approx(0.25)


def test_body_frd_velocity_is_rotated_into_the_world():
    q_enu_flu = quat_from_euler(0.1, -0.2, 0.7)
    v_flu = np.array([1.0, -0.5, 0.25])
    est = Estimator(G)
    est.on_odometry(odometry(1, q_ned_frd=frames.quat_enu_flu_to_ned_frd(q_enu_flu),
                             v=frames.vec_flu_to_frd(v_flu), child=mavlink.MAV_FRAME_BODY_FRD), 0.0)
    np.testing.assert_allclose(est.estimate.v_enu[0], quat_to_rotmat(q_enu_flu) @ v_flu, atol=1e-12)


def test_acceleration_is_the_rotated_specific_force_minus_gravity():
    """a_enu = R f_flu - g e3: hovering gives zero, a tilted vehicle at hover thrust accelerates sideways."""
    est = Estimator(G)
    est.on_highres_imu(imu(1), 0.0)
    est.on_odometry(odometry(1, q_ned_frd=(1.0, 0.0, 0.0, 0.0)), 0.0)
    np.testing.assert_allclose(est.estimate.a_enu[0], 0.0, atol=1e-12)
    q = quat_from_euler(0.3, 0.0, 0.0)                      # rolled 0.3 rad about FLU x
    f_flu = np.array([0.0, 0.0, G])
    est.on_odometry(odometry(2, q_ned_frd=frames.quat_enu_flu_to_ned_frd(q)), 0.0)
    est.on_highres_imu(imu(2, acc_frd=frames.vec_flu_to_frd(f_flu)), 0.0)     # IMU after ODOMETRY: same answer
    np.testing.assert_allclose(est.estimate.a_enu[0], quat_to_rotmat(q) @ f_flu - [0, 0, G], atol=1e-12)


def test_angular_acceleration_is_the_filtered_gyro_slope():
    """A gyro ramp of 2 rad/s^2 about FLU y: the dirty derivative settles on the slope, FRD sign flipped back."""
    est = Estimator(G, omega_dot_tau_s=0.005)
    for k in range(200):                                    # 0.8 s of 4 ms samples, tau = 5 ms
        est.on_highres_imu(imu(k * 4000, gyro_frd=(0.0, -2.0 * k * 0.004, 0.0)), 0.0)
    np.testing.assert_allclose(est.estimate.omega_dot_flu[0], [0.0, 2.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("field", ["x", "vz", "rollspeed"])
def test_non_finite_odometry_is_refused(field):
    est = Estimator(G)
    est.on_odometry(odometry(1), 0.0)
    msg = odometry(2)
    setattr(msg, field, math.nan)
    assert not est.on_odometry(msg, 1.0)
    assert est.stats.non_finite == 1 and est.odometry_time_usec == 1 and est.odometry_rx_s == 0.0
    np.testing.assert_allclose(est.estimate.p_enu[0], [2.0, 1.0, 3.0])


def test_degenerate_quaternion_and_unknown_frames_are_refused():
    est = Estimator(G)
    assert not est.on_odometry(odometry(1, q_ned_frd=(0.0, 0.0, 0.0, 0.0)), 0.0)
    assert not est.on_odometry(odometry(2, child=mavlink.MAV_FRAME_LOCAL_FRD), 0.0)
    msg = odometry(3)
    msg.frame_id = mavlink.MAV_FRAME_BODY_FRD
    assert not est.on_odometry(msg, 0.0)
    assert est.stats.non_finite == 1 and est.stats.bad_frame == 2 and est.odometry_time_usec == -1
    assert not est.on_highres_imu(imu(1, acc_frd=(math.inf, 0.0, 0.0)), 0.0) and est.stats.non_finite == 2


def test_a_sample_not_newer_than_the_last_is_not_fresh_telemetry():
    est = Estimator(G)
    assert est.on_odometry(odometry(10), 1.0) and est.on_highres_imu(imu(10), 1.0)
    assert not est.on_odometry(odometry(10), 2.0) and not est.on_odometry(odometry(9), 2.0)
    assert not est.on_highres_imu(imu(10), 2.0)
    assert est.stats.not_newer == 3 and est.odometry_age_s(2.0) == pytest.approx(1.0)
    assert (est.odometry_time_usec, est.imu_time_usec) == (10, 10)      # the repeats left the sample as it was


def _ramp(est, n, t0_us=0, dt_us=4000, imu_ok=True, rate_slope=2.0, acc=1.5):
    """n sample pairs of a vehicle whose roll rate grows at `rate_slope` [rad/s^2] and north velocity at `acc`
    [m/s^2]; the HIGHRES_IMU of each pair is the true one, or (imu_ok False) the first one again (frozen)."""
    for k in range(n):
        t = t0_us + k * dt_us
        gyro = rate_slope * t * 1e-6
        frozen = not imu_ok and est.stats.imu > 0
        est.on_highres_imu(imu(t, acc_frd=(acc, 0.0, -G), gyro_frd=(est._last_imu[3] if frozen else gyro, 0.0, 0.0)),
                           now_s=t * 1e-6)
        est.on_odometry(odometry(t, v=(acc * t * 1e-6, 0.0, 0.0), rates=(gyro, 0.0, 0.0)), now_s=t * 1e-6)


def test_without_a_usable_imu_the_derivatives_come_from_odometry_and_come_back_bumplessly():
    est = Estimator(G)
    _ramp(est, 50)
    assert not est.imu_fallback and est.stats.imu_fallback == 0
    imu_omega_dot = est.estimate.omega_dot_flu[0].copy()
    np.testing.assert_allclose(imu_omega_dot, [2.0, 0.0, 0.0], atol=1e-6)        # the gyro's slope, FLU
    _ramp(est, 20, t0_us=50 * 4000, imu_ok=False)                                 # the IMU freezes: refused
    assert est.imu_fallback and est.stats.frozen > 0 and est.stats.imu_fallback == 20
    np.testing.assert_allclose(est.estimate.omega_dot_flu[0], [2.0, 0.0, 0.0], atol=1e-6)  # ODOMETRY's rates' slope
    np.testing.assert_allclose(est.estimate.a_enu[0], [0.0, 1.5, 0.0], atol=1e-6)  # its velocity's slope, ENU
    _ramp(est, 3, t0_us=70 * 4000)                                                # the IMU is back
    assert not est.imu_fallback
    np.testing.assert_allclose(est.estimate.omega_dot_flu[0], [2.0, 0.0, 0.0], atol=1e-6)   # no jump either way


def test_an_imu_that_stops_arriving_is_replaced_after_imu_fallback_s():
    from offboard.flight.core.estimator import IMU_FALLBACK_S
    est = Estimator(G)
    _ramp(est, 10)
    last = 9 * 4000
    for k in range(1, 30):                                  # ODOMETRY only from here
        t = last + k * 4000
        est.on_odometry(odometry(t, v=(1.5 * t * 1e-6, 0.0, 0.0), rates=(2.0 * t * 1e-6, 0.0, 0.0)), now_s=t * 1e-6)
        assert est.imu_fallback == (k * 4000 * 1e-6 > IMU_FALLBACK_S)
