"""The app's telemetry intake (offboard.flight.core.intake), driven directly with real MAVLink messages: when a sample is
complete, and the lines it says about refused samples and the IMU fallback. No socket, no flight object."""
from __future__ import annotations

import math

from mavlink_bridge import mavlink, messages
from offboard.flight.core.estimator import Estimator
from offboard.flight.core.intake import Sample, TelemetryIntake

G = 9.81


def odometry(t_us, v=(0.5, -0.25, 0.1), x=1.0):
    return messages.odometry(time_usec=t_us, position_ned=(x, 2.0, -3.0), q_ned_frd=(1.0, 0.0, 0.0, 0.0),
                             velocity_ned=v, rates_frd=(0.1, 0.2, 0.3), child_frame_id=mavlink.MAV_FRAME_LOCAL_NED)


def imu(t_us, acc=(0.0, 0.0, -G)):
    return messages.highres_imu(time_usec=t_us, acc_frd=acc, gyro_frd=(1e-6 * t_us, 0.0, 0.0))   # never frozen


def intake():
    lines = []
    return TelemetryIntake(Estimator(G), lambda text, level: lines.append((level, text))), lines


def test_a_sample_is_complete_once_its_odometry_has_its_imu_in_either_order():
    take, _ = intake()
    assert take.on_odometry(odometry(4000), 0.0) is Sample.WAITING        # no IMU yet
    assert take.on_imu(imu(4000), 0.0) is Sample.COMPLETE                 # its IMU came
    assert take.on_imu(imu(8000), 0.0) is Sample.WAITING                  # the IMU first ...
    assert take.on_odometry(odometry(8000, x=1.1), 0.0) is Sample.COMPLETE   # ... then its ODOMETRY


def test_an_odometry_waiting_for_its_imu_is_superseded_by_the_next_one():
    take, _ = intake()
    take.on_imu(imu(1000), 0.0)
    take.on_odometry(odometry(1000), 0.0)
    assert take.on_odometry(odometry(5000, x=1.1), 0.0) is Sample.WAITING    # IMU 5000 missing
    assert take.on_odometry(odometry(9000, x=1.2), 0.0) is Sample.COMPLETE   # the waiting one is given up


def test_nothing_is_complete_before_both_kinds_have_arrived_once():
    take, _ = intake()
    assert take.on_odometry(odometry(1000), 0.0) is Sample.WAITING
    assert take.on_odometry(odometry(2000, x=1.1), 0.0) is Sample.WAITING    # superseded, but no IMU ever
    assert take.on_imu(imu(2000), 0.0) is Sample.WAITING                     # the pending one was given up
    assert take.on_odometry(odometry(3000, x=1.2), 0.0) is Sample.WAITING
    assert take.on_imu(imu(3000), 0.0) is Sample.COMPLETE


def test_refused_samples_are_said_once_and_their_end_once():
    take, lines = intake()
    take.on_imu(imu(1000), 0.0)
    take.on_odometry(odometry(1000), 0.0)
    for k in range(2, 5):
        assert take.on_odometry(odometry(k * 1000, v=(math.nan, 0.0, 0.0)), 0.0) is Sample.REFUSED
    assert take.refused_kinds() == {"ODOMETRY"}
    assert take.on_odometry(odometry(6000, x=1.3), 0.0) is Sample.WAITING
    assert take.refused_kinds() == frozenset()
    assert lines == [("WARN", "telemetry refused: ODOMETRY: non-finite field or degenerate quaternion; flying on "
                              "the last valid sample"),
                     ("INFO", "ODOMETRY valid again (3 samples refused so far)")]


def test_the_imu_fallback_is_said_on_each_change():
    take, lines = intake()
    take.on_imu(imu(1000), 0.0)
    take.on_odometry(odometry(1000), 0.0)
    assert take.on_imu(imu(2000, acc=(1e3, 0.0, 0.0)), 0.0) is Sample.REFUSED   # beyond 16 g
    take.on_odometry(odometry(2000, x=1.1), 0.0)                                # flies on ODOMETRY alone
    take.on_imu(imu(3000), 0.0)
    take.on_odometry(odometry(3000, x=1.2), 0.0)                                # the IMU is back
    assert [text.split(":")[0] for _, text in lines] == ["telemetry refused", "no usable HIGHRES_IMU",
                                                          "HIGHRES_IMU valid again (1 samples refused so far)",
                                                          "HIGHRES_IMU in use again"]
