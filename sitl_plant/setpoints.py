"""Offboard setpoint messages -> validated setpoints for the on-board controller (pure; frames via the bridge).

PX4's rules (mavlink_receiver.cpp, px4-mavlink.md section 4), plus the plant's refusals of values a real vehicle
cannot mean. A refused message is not a setpoint at all: it is not proof of life and does not advance lockstep.

SET_ATTITUDE_TARGET (82), type_mask bits ROLL_RATE_IGN 1, PITCH_RATE_IGN 2, YAW_RATE_IGN 4, THRUST_BODY_SET 32,
THROTTLE_IGN 64, ATTITUDE_IGN 128:
  - ATTITUDE_IGN set: body rates; roll and pitch rates must both be given (PX4 ignores the message otherwise),
    an ignored yaw rate means 0; thrust required.
  - ATTITUDE_IGN clear: attitude q (NED <- FRD, normalised here as PX4 does) + thrust; a given yaw rate is the yaw
    feed-forward. THROTTLE_IGN is refused (newer PX4 no longer counts it as proof of life, PR #27627).
  - thrust in [0, 1] (MC: along -z FRD); with THRUST_BODY_SET, thrust_body[2] in [-1, 0] is used instead.
SET_POSITION_TARGET_LOCAL_NED (84): frames LOCAL_NED (1) and BODY_NED (8, velocity turned by yaw only,
  acceleration by the attitude, position not used); FORCE (512) refused; each position / velocity / acceleration
  component not ignored must be finite, at least one must be set; yaw / yaw rate optional.
SET_ACTUATOR_CONTROL_TARGET (139), group 0 only: controls[0..2] roll, pitch, yaw in [-1, 1] with PX4's FRD signs,
  controls[3] thrust in [0, 1] (PX4 v1.13 actuator_controls_0; PX4 >= 1.14 ignores the message).

Bounds that are not PX4's but the plant's sanity limits ("out of range"): |rates| <= 20 rad/s, |q| in
[0.5, 1.5] before normalising, |position| <= 10 km, |velocity| <= 100 m/s, |acceleration| <= 100 m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_bridge import frames
from mavlink_bridge.codec import mavlink
from sitl_plant.commander import SetpointKind
from sitl_plant.onboard import (ACTUATOR, ATTITUDE, POSITION, RATES, SP_A, SP_CONTROLS, SP_P, SP_Q, SP_RATES, SP_THRUST,
                                SP_V, SP_YAW, SP_YAW_RATE, empty_setpoint)
from sitl_plant.vehicle.rotations import quat_to_rotmat

MAX_RATE_RAD_S = 20.0
MAX_POSITION_M = 1.0e4
MAX_VELOCITY_M_S = 100.0
MAX_ACCELERATION_M_S2 = 100.0

_ROLL_IGN, _PITCH_IGN, _YAW_IGN, _THRUST_BODY, _THROTTLE_IGN, _ATTITUDE_IGN = 1, 2, 4, 32, 64, 128
_X_IGN, _VX_IGN, _AX_IGN, _FORCE, _YAW_POS_IGN, _YAW_RATE_POS_IGN = 0x1, 0x8, 0x40, 0x200, 0x400, 0x800


@dataclass(frozen=True)
class Setpoint:
    kind: SetpointKind
    control_mode: int            # sitl_plant.onboard mode
    values: np.ndarray           # sitl_plant.onboard setpoint vector (ENU / FLU, NaN = not set)
    echo_time_s: float           # the telemetry time the client says it computed this from (lockstep statistics)


@dataclass(frozen=True)
class Refusal:
    reason: str                  # STATUSTEXT text, e.g. "Offboard: thrust must be in [0, 1]"


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def attitude_target(msg) -> Setpoint | Refusal:
    mask = msg.type_mask
    sp = empty_setpoint()
    if mask & _THRUST_BODY:
        body = getattr(msg, "thrust_body", None)      # a MAVLink 2 extension some dialects lack
        tz = body[2] if body is not None and len(body) == 3 else math.nan
        if not (_finite(tz) and -1.0 <= tz <= 0.0):
            return Refusal("Offboard: thrust_body z must be in [-1, 0]")
        thrust = -tz
    else:
        if mask & _THROTTLE_IGN:
            return Refusal("Offboard: attitude setpoint without thrust refused")
        thrust = msg.thrust
        if not (_finite(thrust) and 0.0 <= thrust <= 1.0):
            return Refusal("Offboard: thrust must be in [0, 1]")
    sp[SP_THRUST] = thrust
    rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    if mask & _ATTITUDE_IGN:
        if mask & (_ROLL_IGN | _PITCH_IGN):
            return Refusal("Offboard: body rates need roll and pitch rates")
        yaw_rate = 0.0 if mask & _YAW_IGN else rates[2]
        if not _finite(rates[0], rates[1], yaw_rate) or max(abs(rates[0]), abs(rates[1]),
                                                            abs(yaw_rate)) > MAX_RATE_RAD_S:
            return Refusal("Offboard: body rates must be finite, |rate| <= 20 rad/s")
        sp[SP_RATES] = frames.rates_frd_to_flu((rates[0], rates[1], yaw_rate))
        return Setpoint(SetpointKind.BODY_RATE, RATES, sp, msg.time_boot_ms * 1e-3)
    q = np.asarray(msg.q, dtype=float)
    norm = float(np.sqrt(q @ q)) if np.all(np.isfinite(q)) else math.nan
    if not (_finite(norm) and 0.5 <= norm <= 1.5):
        return Refusal("Offboard: attitude quaternion must be finite and unit")
    sp[SP_Q] = frames.quat_ned_frd_to_enu_flu(q / norm)
    if not mask & _YAW_IGN:
        if not (_finite(rates[2]) and abs(rates[2]) <= MAX_RATE_RAD_S):
            return Refusal("Offboard: yaw rate must be finite, |rate| <= 20 rad/s")
        sp[SP_YAW_RATE] = -rates[2]          # NED yaw rate (clockwise) -> ENU (anticlockwise)
    return Setpoint(SetpointKind.ATTITUDE, ATTITUDE, sp, msg.time_boot_ms * 1e-3)


def _vector(values, first_bit: int, mask: int, limit: float, what: str) -> np.ndarray | Refusal:
    """A NED triple with NaN where its ignore bit (first_bit << axis) is set; Refusal if a given one is bad."""
    out = np.full(3, math.nan)
    for i in range(3):
        if mask & (first_bit << i):
            continue
        v = values[i]
        if not (_finite(v) and abs(v) <= limit):
            return Refusal(f"Offboard: {what} must be finite, |{what}| <= {limit:g}")
        out[i] = v
    return out


def position_target(msg, q_enu_flu: np.ndarray) -> Setpoint | Refusal:
    mask = msg.type_mask
    frame = msg.coordinate_frame
    if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
        return Refusal(f"Offboard: position target frame {frame} not supported")
    if mask & _FORCE:
        return Refusal("Offboard: force setpoints not supported")
    groups = []
    for values, bits, limit, what in (((msg.x, msg.y, msg.z), _X_IGN, MAX_POSITION_M, "position"),
                                      ((msg.vx, msg.vy, msg.vz), _VX_IGN, MAX_VELOCITY_M_S, "velocity"),
                                      ((msg.afx, msg.afy, msg.afz), _AX_IGN, MAX_ACCELERATION_M_S2,
                                       "acceleration")):
        v = _vector(values, bits, mask, limit, what)
        if isinstance(v, Refusal):
            return v
        groups.append(v)
    p_ned, v_ned, a_ned = groups
    if frame == mavlink.MAV_FRAME_BODY_NED:
        p_ned = np.full(3, math.nan)         # PX4 uses no position in BODY_NED
    if np.all(np.isnan(p_ned)) and np.all(np.isnan(v_ned)) and np.all(np.isnan(a_ned)):
        return Refusal("Offboard: position target with nothing set")
    sp = empty_setpoint()
    if frame == mavlink.MAV_FRAME_BODY_NED:
        # PX4 turns BODY_NED velocity by the yaw only and acceleration by the whole attitude (FRD -> NED).
        r_ned_frd = quat_to_rotmat(np.ascontiguousarray(frames.quat_enu_flu_to_ned_frd(q_enu_flu)))
        c, s = r_ned_frd[0, 0], r_ned_frd[1, 0]
        h = math.hypot(c, s) or 1.0
        c, s = c / h, s / h
        v_ned = np.array([c * v_ned[0] - s * v_ned[1], s * v_ned[0] + c * v_ned[1], v_ned[2]])
        a_ned = r_ned_frd @ a_ned
    sp[SP_P] = frames.vec_ned_to_enu(p_ned)
    sp[SP_V] = frames.vec_ned_to_enu(v_ned)
    sp[SP_A] = frames.vec_ned_to_enu(a_ned)
    if not mask & _YAW_POS_IGN:
        if not (_finite(msg.yaw) and abs(msg.yaw) <= 2 * math.pi):
            return Refusal("Offboard: yaw must be finite, |yaw| <= 2 pi")
        sp[SP_YAW] = frames.yaw_ned_to_enu(msg.yaw)
    if not mask & _YAW_RATE_POS_IGN:
        if not (_finite(msg.yaw_rate) and abs(msg.yaw_rate) <= MAX_RATE_RAD_S):
            return Refusal("Offboard: yaw rate must be finite, |rate| <= 20 rad/s")
        sp[SP_YAW_RATE] = -msg.yaw_rate
    return Setpoint(SetpointKind.POSITION, POSITION, sp, msg.time_boot_ms * 1e-3)


def actuator_target(msg) -> Setpoint | Refusal:
    if msg.group_mlx != 0:
        return Refusal(f"Offboard: actuator group {msg.group_mlx} not supported (group 0 only)")
    c = msg.controls
    if not (_finite(*c[:4]) and all(-1.0 <= v <= 1.0 for v in c[:3]) and 0.0 <= c[3] <= 1.0):
        return Refusal("Offboard: actuator controls must be roll/pitch/yaw in [-1, 1], thrust in [0, 1]")
    sp = empty_setpoint()
    sp[SP_CONTROLS.start:SP_CONTROLS.start + 3] = frames.vec_frd_to_flu_one(c[0], c[1], c[2])   # PX4 FRD -> FLU
    sp[SP_CONTROLS.start + 3] = c[3]
    return Setpoint(SetpointKind.ACTUATOR, ACTUATOR, sp, msg.time_usec * 1e-6)
