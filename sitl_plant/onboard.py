"""The plant's on-board controller: the PX4-like cascade entered at the level a setpoint asks for, then the mixer.

One numba kernel per control tick does what PX4's mc_pos_control, mc_att_control, mc_rate_control and the
mixer do in turn, so a lockstep tick costs one call (`sitl_plant.vehicle.px4_control` kernels composed with
`sitl_plant.vehicle.mixer.mix_one`):

  POSITION  p/v/a setpoint (ENU, NaN = not set), yaw -> PositionControl -> attitude + thrust -> ...
  ATTITUDE  q setpoint (ENU <- FLU) + thrust (+ yaw-rate feed-forward) -> AttitudeControl -> ...
  RATES     body rates (FLU) + thrust -> RateControl -> normalised torque -> mixer
  ACTUATOR  normalised roll, pitch, yaw (FLU signs), thrust -> mixer      (PX4 v1.13 actuator_controls_0)
  IDLE      motors at their minimum speed (disarmed, or armed and landed in an auto mode)

The mixer works in PX4's output space (`sitl_plant.vehicle.mixer`): out_i in [out_min, 1] by geometry and desaturation,
motor speed command u_ci = u_max out_i, so thrust grows with out^2 as on PX4 SITL.

The loops run on the plant's true state (an ideal estimator); the acceleration and angular acceleration that PX4
takes from its estimator and its gyro derivative are finite differences of the true velocity and rates over one
control period. The control period is 4 ms (250 Hz, PX4 SITL's IMU rate and so its rate-loop rate).
"""
from __future__ import annotations

import math

import numpy as np

from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.mixer import Mixer, mix_one, realised_one
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.px4_control import (AttitudeGains, PositionGains, RateGains, attitude_step, axis_saturation,
                                            pack_attitude_gains, pack_position_gains, pack_rate_gains, position_step,
                                            rate_step)
from sitl_plant.vehicle.rotations import yaw_from_quat_one

CONTROL_PERIOD_S = 0.004

IDLE, ACTUATOR, RATES, ATTITUDE, POSITION = 0, 1, 2, 3, 4
MODE_NAMES = {IDLE: "idle", ACTUATOR: "actuator", RATES: "rates", ATTITUDE: "attitude", POSITION: "position"}

# Setpoint vector layout (ENU / FLU, NaN = not set).
SP_P, SP_V, SP_A = slice(0, 3), slice(3, 6), slice(6, 9)
SP_Q = slice(9, 13)
SP_RATES = slice(13, 16)
SP_THRUST, SP_YAW, SP_YAW_RATE = 16, 17, 18
SP_CONTROLS = slice(19, 23)
SP_DIM = 23

# Kernel state vector: previous velocity and rates (for the finite differences), a "have previous" flag.
_S_V, _S_W, _S_HAVE = 0, 3, 6
_S_DIM = 7


_EMPTY_SETPOINT = np.full(SP_DIM, np.nan)


def empty_setpoint() -> np.ndarray:
    """A setpoint vector with nothing set (NaN), a fresh copy."""
    return _EMPTY_SETPOINT.copy()


@njit(cache=True)
def _control(mode, sp, x, state, pos_g, att_g, rate_g, hover, gravity, vel_int, rate_int, sat_pos, sat_neg,
             landed, dt, out_min, u_max, u_out, controls_out, att_out):
    """One tick: u_out (4,) motor speed command [rad/s]; controls_out (4,) normalised controls asked of the
    mixer; att_out (5,) the attitude setpoint and thrust the cascade used (for ATTITUDE_TARGET)."""
    p, v, q, w = x[0:3], x[3:6], x[6:10], x[10:13]
    if state[_S_HAVE] != 0.0:
        a_meas = (v - state[_S_V:_S_V + 3]) / dt
        w_dot = (w - state[_S_W:_S_W + 3]) / dt
    else:
        a_meas = np.zeros(3)
        w_dot = np.zeros(3)
    for k in range(3):
        state[_S_V + k], state[_S_W + k] = v[k], w[k]
    state[_S_HAVE] = 1.0
    out = np.empty(4)    # PX4 actuator outputs
    if mode == IDLE:
        for i in range(4):
            controls_out[i] = 0.0
            u_out[i] = u_max * out_min
        return
    thrust = sp[16]
    q_sp = sp[9:13].copy()
    rates_sp = np.zeros(3)
    if mode == POSITION:
        thr = np.empty(3)
        v_sp = np.empty(3)
        a_sp = np.empty(3)
        yaw_now = yaw_from_quat_one(q)
        position_step(pos_g, hover, gravity, p, v, a_meas, sp[0:3], sp[3:6], sp[6:9], sp[17], yaw_now, vel_int, dt,
                      thr, q_sp, v_sp, a_sp)
        thrust = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
    if mode == POSITION or mode == ATTITUDE:
        attitude_step(att_g, q, q_sp, sp[18], rates_sp)
    elif mode == RATES:
        for i in range(3):
            rates_sp[i] = 0.0 if math.isnan(sp[13 + i]) else sp[13 + i]
    if mode == ACTUATOR:
        for i in range(4):
            controls_out[i] = sp[19 + i]
    else:
        torque = np.empty(3)
        rate_step(rate_g, w, rates_sp, w_dot, sat_pos, sat_neg, landed, rate_int, dt, torque)
        for i in range(3):
            controls_out[i] = torque[i]
        controls_out[3] = thrust
    mix_one(controls_out[0], controls_out[1], controls_out[2], controls_out[3], out_min, out)
    realised = np.empty(4)
    realised_one(out, realised)
    axis_saturation(controls_out, realised, sat_pos, sat_neg)
    for i in range(4):
        u_out[i] = u_max * out[i]
        att_out[i] = q_sp[i]
    att_out[4] = thrust


class OnboardController:
    """The cascade's gains, integrators and filters for one vehicle; `update` returns the motor command."""

    def __init__(self, params: VehicleParams, position: PositionGains, attitude: AttitudeGains, rate: RateGains,
                 hover_thrust: float) -> None:
        mixer = Mixer(params)
        self.out_min = float(mixer.out_min[0])
        self.u_max = float(mixer.u_max[0])
        self.gravity = params.gravity_m_s2
        self.set_gains(position, attitude, rate, hover_thrust)
        self.vel_int = np.zeros(3)            # velocity integrator [m/s^2]
        self.rate_int = np.zeros(3)           # rate integrators [normalised torque]
        self.sat_pos = np.zeros(3, dtype=np.bool_)
        self.sat_neg = np.zeros(3, dtype=np.bool_)
        self._state = np.zeros(_S_DIM)
        self.u_cmd = np.zeros(4)              # last motor command [rad/s]
        self.controls = np.zeros(4)           # last normalised controls asked of the mixer (FLU signs)
        self.attitude_sp = np.array([1.0, 0.0, 0.0, 0.0, 0.0])   # q_sp (ENU <- FLU), thrust of the last tick

    def set_gains(self, position: PositionGains, attitude: AttitudeGains, rate: RateGains,
                  hover_thrust: float) -> None:
        """New gains (PARAM_SET); Px4ControlError if they are inconsistent."""
        self._pos_g = pack_position_gains(position)
        self._att_g = pack_attitude_gains(attitude)
        self._rate_g = pack_rate_gains(rate)
        self.hover_thrust = float(hover_thrust)

    def reset(self) -> None:
        """Integrators to zero (on arming and on entering a mode, as PX4 resets its controllers)."""
        self.vel_int[:] = 0.0
        self.rate_int[:] = 0.0
        self.sat_pos[:] = False
        self.sat_neg[:] = False

    def update(self, mode: int, setpoint: np.ndarray, x: np.ndarray, landed: bool, dt: float) -> np.ndarray:
        """Motor speed command (4,) [rad/s] for one control tick of dt [s] from the true state x (17,)."""
        _control(mode, setpoint, x, self._state, self._pos_g, self._att_g, self._rate_g, self.hover_thrust,
                 self.gravity, self.vel_int, self.rate_int, self.sat_pos, self.sat_neg, landed, dt, self.out_min,
                 self.u_max, self.u_cmd, self.controls, self.attitude_sp)
        return self.u_cmd
