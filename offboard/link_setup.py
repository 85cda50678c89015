"""What the app asks of the link before and around the flight, each number beside the rule it protects: command
retries, the telemetry it requests and the streams it switches off, the wait for the first telemetry."""
from __future__ import annotations

from mavlink_bridge import mavlink
from offboard.supervisor import GROUND_SILENCE_S

# Attempts per command of the flight sequence (stream rates, OFFBOARD, arm, Land, disarm), 0.5 s each: 10 in real
# time (0.12 % failures per command at 30 % loss each way, 5 s at most on a dead link; the commands are idempotent
# at PX4), MAVSDK's 3 in lockstep, where nothing is lost and the timeout must notice a dead plant within the 2 s
# the app has to stop. Why, with the measurement: docs/offboard-app.md, "Why it is so".
COMMAND_ATTEMPTS = 10
LOCKSTEP_COMMAND_ATTEMPTS = 3


def command_attempts(lockstep: bool) -> int:
    return LOCKSTEP_COMMAND_ATTEMPTS if lockstep else COMMAND_ATTEMPTS


TELEMETRY_TIMEOUT_S = GROUND_SILENCE_S   # for ODOMETRY + HIGHRES_IMU after requesting them
KICK_PERIOD_S = 0.1             # idle setpoint while waiting for telemetry (starts a lockstep plant's clock) ...
# ... in lockstep only once the plant's first telemetry set, which it repeats every wall second until the first
# setpoint (docs/lockstep.md 1), has had time to arrive: so every flight starts from simulated time 0.
LOCKSTEP_KICK_AFTER_S = 1.2


def kick_after_s(lockstep: bool) -> float:
    """How long after requesting telemetry the app starts kicking the vehicle with idle setpoints [s]."""
    return LOCKSTEP_KICK_AFTER_S if lockstep else 0.0


STATUS_RATE_HZ = 10.0           # EXTENDED_SYS_STATE (landed state), PX4 onboard default is 5 Hz
# Streams of PX4's onboard link (px4-mavlink.md section 5) the app does not use; switched off (interval -1) because
# every message costs both sides a pack or a parse per control step, and lockstep runs them in series.
UNUSED_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  mavlink.MAVLINK_MSG_ID_ALTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
                  mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_TIMESYNC,
                  mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                  mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW)


def telemetry_requests(rate_hz: float) -> list[tuple[list[float], str, bool]]:
    """(SET_MESSAGE_INTERVAL parameters, what, required) for the telemetry a flight needs: ODOMETRY and HIGHRES_IMU
    at the control rate, then EXTENDED_SYS_STATE (the landed state; without it the landing is seen from the
    disarm, so a vehicle that refuses it is still flown)."""
    interval_us = 1e6 / rate_hz
    return [([mavlink.MAVLINK_MSG_ID_ODOMETRY, interval_us], f"requesting ODOMETRY at {rate_hz:g} Hz", True),
            ([mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, interval_us], f"requesting HIGHRES_IMU at {rate_hz:g} Hz", True),
            ([mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6 / STATUS_RATE_HZ], "requesting EXTENDED_SYS_STATE",
             False)]
