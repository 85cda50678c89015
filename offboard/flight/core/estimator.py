"""The offboard app's state estimate, from the vehicle's telemetry only (ODOMETRY and HIGHRES_IMU).

- ODOMETRY (331): position, velocity, attitude and body rates. PX4 sends the pose in LOCAL_NED (frame_id 1) and
  the velocity in LOCAL_NED (child_frame_id 1; <= v1.13 used BODY_FRD, 12); both velocity frames are taken, any
  other frame is refused (px4-mavlink.md section 5).
- HIGHRES_IMU (105): the accelerometer's specific force f (body FRD), turned into the acceleration the position
  loop needs, a_enu = R(q) f_flu - g e3 (control-law.md section 3 (b), with the controller's nominal g), and the
  gyro, whose dirty derivative s / (tau s + 1) is the angular acceleration (section 3 (c); no MAVLink message
  carries it). The derivative steps on the IMU's own time stamps, so it is independent of the control rate.

Without a usable HIGHRES_IMU (its last sample refused, or none for IMU_FALLBACK_S of vehicle time before the
ODOMETRY) the estimate falls back on ODOMETRY alone: the angular acceleration is the dirty derivative of
ODOMETRY's body rates and the acceleration that of its velocity, on ODOMETRY's time stamps (`imu_fallback`,
counted in `stats.imu_fallback`). A controller then keeps flying on a state it can trust instead of holding an
open-loop command (docs/offboard-app.md, "Why it is so"). When the IMU comes back, its derivative restarts from
the ODOMETRY one, bumplessly.

Every NED/FRD -> ENU/FLU conversion goes through `mavlink_bridge.frames`. A sample with a non-finite field, a
degenerate quaternion or an unknown frame is refused and counted; so is one not newer than the last accepted
(time_usec), so a repeated datagram never counts as fresh telemetry. The caller passes its clock (`now_s`) in;
staleness is measured against it.

Sensor faults are refused the same way (issue 9, counted apart so the app can say what it saw):
- out of range: an accelerometer axis beyond +-16 g or a gyro axis beyond +-2000 deg/s, the full scale PX4 sets
  on its IMUs (e.g. the ICM-42688-P driver): no real sensor reports more, so such a sample is a fault, not a
  motion. (A spike within the range is indistinguishable from a real knock and goes through.)
- frozen: a sample whose every field the estimator uses equals the previous sample's while its time stamp moved
  on, although the vehicle is moving (ODOMETRY velocity or HIGHRES_IMU gyro not exactly zero): a moving vehicle's
  state never repeats to the last bit, a driver that stopped updating its data does. At rest on the ground the
  plant's state repeats legitimately, and is then accepted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_bridge import frames, mavlink
from offboard.controllers.base import Estimate
from offboard.controllers.filters import DirtyDerivative
from sitl_plant.vehicle.jit_cache import njit

DEFAULT_OMEGA_DOT_TAU_S = 0.005     # dirty-derivative time constant: control-law.md section 3 (c), 5-10 ms
_VELOCITY_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
_QUAT_NORM_TOL = 0.1                # |q| outside 1 +- this is a broken sample, not rounding
IMU_FALLBACK_S = 0.05               # [s] of vehicle time without an accepted HIGHRES_IMU: ODOMETRY alone (2.5
                                    # periods of PX4's 50 Hz onboard default; the app asks for its control rate)
ACCEL_RANGE_M_S2 = 16.0 * 9.80665   # PX4's IMU full scale: +-16 g ...
GYRO_RANGE_RAD_S = math.radians(2000.0)   # ... and +-2000 deg/s


@njit(cache=True)
def _acceleration(q: np.ndarray, f: np.ndarray, g: float, out: np.ndarray) -> None:
    """out = R(q) f - g e3 (q: w, x, y, z, body FLU -> world ENU; f: specific force FLU)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    fx, fy, fz = f[0], f[1], f[2]
    out[0] = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
    out[1] = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
    out[2] = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz - g


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


@dataclass
class EstimatorStats:
    odometry: int = 0              # accepted samples
    imu: int = 0
    not_newer: int = 0             # refused: time_usec not after the last accepted one of its kind
    non_finite: int = 0            # refused: NaN / inf in a field used, or a degenerate quaternion
    bad_frame: int = 0             # refused: an ODOMETRY frame the estimator does not handle
    out_of_range: int = 0          # refused: HIGHRES_IMU beyond the sensors' full scale
    frozen: int = 0                # refused: the same values again while the vehicle moves
    imu_fallback: int = 0          # ODOMETRY samples taken without a usable HIGHRES_IMU (derivatives from ODOMETRY)

    @property
    def faults(self) -> int:
        """Samples refused for what they said (not for their time stamp); read per sample by the app, so no dict."""
        return self.non_finite + self.bad_frame + self.out_of_range + self.frozen

    def faults_by_reason(self) -> dict[str, int]:
        """Those refusals per reason, in words (the flight summary's)."""
        return {"non-finite": self.non_finite, "frozen": self.frozen, "out of range": self.out_of_range,
                "unknown frame": self.bad_frame}


class Estimator:
    """Holds the latest `Estimate` (N = 1) and when each telemetry kind last arrived."""

    def __init__(self, gravity_m_s2: float, omega_dot_tau_s: float = DEFAULT_OMEGA_DOT_TAU_S) -> None:
        self.gravity = float(gravity_m_s2)
        z3 = np.zeros((1, 3))
        self.estimate = Estimate(p_enu=z3.copy(), v_enu=z3.copy(), a_enu=z3.copy(),
                                 q_enu_flu=np.array([[1.0, 0.0, 0.0, 0.0]]), omega_flu=z3.copy(),
                                 omega_dot_flu=z3.copy())
        self.stats = EstimatorStats()
        self.odometry_time_usec = -1          # vehicle time of the last accepted sample [us]; -1: none yet
        self.imu_time_usec = -1
        self.odometry_rx_s = -math.inf        # caller's clock when it arrived [s]
        self.imu_rx_s = -math.inf
        self._f_flu = np.array([0.0, 0.0, self.gravity])    # specific force; level hover until the first IMU
        self._gyro = DirtyDerivative(3, omega_dot_tau_s)
        self._odo_rates = DirtyDerivative(3, omega_dot_tau_s)     # the IMU fallback's omega_dot ...
        self._odo_velocity = DirtyDerivative(3, omega_dot_tau_s)  # ... and acceleration, from ODOMETRY
        self.imu_fallback = False             # the last ODOMETRY was taken without a usable HIGHRES_IMU
        self._imu_refused = False             # a HIGHRES_IMU was refused for its content since the last accepted
        self._last_odometry: tuple | None = None             # the fields of the last sample seen (frozen check)
        self._last_imu: tuple | None = None
        self.last_refusal = ""                                # "ODOMETRY: non-finite field" etc., for the app

    def odometry_age_s(self, now_s: float) -> float:
        return now_s - self.odometry_rx_s

    def on_odometry(self, msg, now_s: float) -> bool:
        """Take an ODOMETRY message; True if it was accepted as a new sample."""
        if msg.time_usec <= self.odometry_time_usec:
            self.stats.not_newer += 1
            return False
        if msg.frame_id != mavlink.MAV_FRAME_LOCAL_NED or msg.child_frame_id not in _VELOCITY_FRAMES:
            return self._refuse("bad_frame", f"ODOMETRY: frame {msg.frame_id} / {msg.child_frame_id} not handled")
        q = msg.q
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if not (_finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed,
                        norm) and abs(norm - 1.0) < _QUAT_NORM_TOL):
            return self._refuse("non_finite", "ODOMETRY: non-finite field or degenerate quaternion")
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, *q, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        frozen = values == self._last_odometry and (msg.vx, msg.vy, msg.vz) != (0.0, 0.0, 0.0)
        self._last_odometry = values
        if frozen:
            return self._refuse("frozen", "ODOMETRY: frozen (the same state again while moving)")
        est = self.estimate
        # The frame maps one float at a time (frames.*_one: the array forms cost 1.7 us a call, here 4 a message)
        est.q_enu_flu[0] = frames.quat_ned_frd_to_enu_flu_one(q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        omega_flu = frames.vec_frd_to_flu_one(msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        est.omega_flu[0] = omega_flu
        est.p_enu[0] = frames.vec_ned_to_enu_one(msg.x, msg.y, msg.z)
        if msg.child_frame_id == mavlink.MAV_FRAME_LOCAL_NED:
            est.v_enu[0] = frames.vec_ned_to_enu_one(msg.vx, msg.vy, msg.vz)
        else:
            v_flu = np.array(frames.vec_frd_to_flu_one(msg.vx, msg.vy, msg.vz))
            _acceleration(est.q_enu_flu[0], v_flu, 0.0, est.v_enu[0])    # R(q) v_flu: a rotation, no gravity
        v_enu = est.v_enu[0].tolist()
        if self.odometry_time_usec < 0:
            self._odo_rates.reset(omega_flu)
            self._odo_velocity.reset(v_enu)
        else:
            dt = (msg.time_usec - self.odometry_time_usec) * 1e-6
            self._odo_rates.step(omega_flu, dt)
            self._odo_velocity.step(v_enu, dt)
        self.odometry_time_usec, self.odometry_rx_s = msg.time_usec, now_s
        self.stats.odometry += 1
        self.imu_fallback = self.imu_time_usec >= 0 and (
            self._imu_refused or (msg.time_usec - self.imu_time_usec) * 1e-6 > IMU_FALLBACK_S)
        if self.imu_fallback:
            self.stats.imu_fallback += 1
            est.omega_dot_flu[:] = self._odo_rates.y
            est.a_enu[:] = self._odo_velocity.y
        else:
            self._update_acceleration()
        return True

    def on_highres_imu(self, msg, now_s: float) -> bool:
        """Take a HIGHRES_IMU message; True if it was accepted as a new sample."""
        if msg.time_usec <= self.imu_time_usec:
            self.stats.not_newer += 1
            return False
        if not _finite(msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro):
            return self._refuse_imu("non_finite", "HIGHRES_IMU: non-finite field")
        if (max(abs(msg.xacc), abs(msg.yacc), abs(msg.zacc)) > ACCEL_RANGE_M_S2
                or max(abs(msg.xgyro), abs(msg.ygyro), abs(msg.zgyro)) > GYRO_RANGE_RAD_S):
            return self._refuse_imu("out_of_range", "HIGHRES_IMU: beyond the sensors' full scale (16 g, 2000 deg/s)")
        values = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
        frozen = values == self._last_imu and values[3:] != (0.0, 0.0, 0.0)
        self._last_imu = values
        if frozen:
            return self._refuse_imu("frozen", "HIGHRES_IMU: frozen (the same reading again while rotating)")
        self._f_flu[:] = frames.vec_frd_to_flu_one(msg.xacc, msg.yacc, msg.zacc)
        gyro_flu = frames.vec_frd_to_flu_one(msg.xgyro, msg.ygyro, msg.zgyro)     # body rates flip as vectors do
        if self.imu_time_usec < 0:
            self._gyro.reset(gyro_flu)            # first sample: no slope yet, start at zero
        elif self.imu_fallback:
            self._gyro.reset(gyro_flu, self._odo_rates.y)     # back from the fallback: continue its derivative
        else:
            dt = (msg.time_usec - self.imu_time_usec) * 1e-6
            self.estimate.omega_dot_flu[:] = self._gyro.step(gyro_flu, dt)
        self.imu_time_usec, self.imu_rx_s = msg.time_usec, now_s
        self._imu_refused = False
        self.stats.imu += 1
        if msg.time_usec <= self.odometry_time_usec:
            self._update_acceleration()           # else the coming ODOMETRY updates it, with its attitude
        return True

    def _refuse_imu(self, counter: str, reason: str) -> bool:
        self._imu_refused = True
        return self._refuse(counter, reason)

    def _refuse(self, counter: str, reason: str) -> bool:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self.last_refusal = reason
        return False

    def _update_acceleration(self) -> None:
        """a_enu = R(q) f_flu - g e3 with the newest attitude and specific force."""
        est = self.estimate
        _acceleration(est.q_enu_flu[0], self._f_flu, self.gravity, est.a_enu[0])
