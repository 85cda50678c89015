"""What the app asks of the link before and around the flight, each number beside the rule it protects: command
retries, the telemetry it requests and the streams it switches off (`request_telemetry`), the wait for the first
telemetry (`wait_for_telemetry`), and before all that the wait for the vehicle's first heartbeat
(`wait_for_vehicle`). They send and hear through what the app passes (its commands, its idle setpoint, the events
its receive loop sets), so they run here without a socket."""
from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence

from mavlink_bridge import mavlink
from offboard.flight.core.flight_types import CONNECT_NOTICE_PERIOD_S, Cause, FlightError
from offboard.flight.core.supervisor import GROUND_SILENCE_S

# The app's `command(command, params, what)`: sends and waits for ACCEPTED, FlightError(REFUSED) otherwise.
SendCommand = Callable[[int, Sequence[float], str], Awaitable[None]]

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


async def wait_for_vehicle(seen: asyncio.Event, endpoint: str, timeout_s: float,
                           event: Callable[[str], None]) -> None:
    """Until `seen` (the first autopilot HEARTBEAT on `endpoint`) is set, a line every CONNECT_NOTICE_PERIOD_S
    (a cold plant compiles its kernels first); FlightError(NO_VEHICLE) after `timeout_s`."""
    try:
        async with asyncio.timeout(timeout_s):
            await _say_while_waiting(seen, endpoint, timeout_s, event)
    except TimeoutError:
        raise FlightError(Cause.NO_VEHICLE, (
            f"no vehicle on {endpoint}: no HEARTBEAT from an autopilot within {timeout_s:g} s "
            f"(expected PX4 or `sitl-plant` sending to this port)")) from None


async def _say_while_waiting(seen: asyncio.Event, endpoint: str, timeout_s: float,
                             event: Callable[[str], None]) -> None:
    """A line every CONNECT_NOTICE_PERIOD_S until `seen`; the caller's timeout is what ends the wait."""
    waited = 0.0
    while True:
        try:
            async with asyncio.timeout(CONNECT_NOTICE_PERIOD_S):
                await seen.wait()
            return
        except TimeoutError:
            waited += CONNECT_NOTICE_PERIOD_S
            event(f"waiting for the vehicle's heartbeat on {endpoint} (sitl-plant may still be compiling) ... "
                  f"{waited:.0f} s of {timeout_s:g} s; Ctrl-C stops")


async def request_telemetry(command: SendCommand, event: Callable[[str, str], None], rate_hz: float) -> None:
    """`telemetry_requests(rate_hz)`, then every UNUSED_STREAMS off; FlightError(REFUSED) when a required stream
    is refused, a warning line (`event`) for the optional one."""
    for params, what, required in telemetry_requests(rate_hz):
        try:
            await command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, params, what)
        except FlightError as exc:
            if required:
                raise
            event(f"{exc}; landing is detected from the disarm instead", "WARN")
    for msg_id in UNUSED_STREAMS:
        try:
            await command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, -1], "")
        except FlightError:
            pass                                  # a stream this vehicle does not have: nothing to stop


async def wait_for_telemetry(arrived: asyncio.Event, kick: Callable[[], None], lockstep: bool,
                             clock: Callable[[], float] = time.monotonic) -> None:
    """Until `arrived` (the first complete sample) is set, calling `kick()` (send an idle setpoint) every
    KICK_PERIOD_S from `kick_after_s(lockstep)` on; FlightError(NO_VEHICLE) after TELEMETRY_TIMEOUT_S [s of
    `clock`]."""
    start = clock()
    kick_from = start + kick_after_s(lockstep)
    while not arrived.is_set():
        if clock() > start + TELEMETRY_TIMEOUT_S:
            raise FlightError(Cause.NO_VEHICLE, f"no telemetry: ODOMETRY and HIGHRES_IMU not received within "
                                                f"{TELEMETRY_TIMEOUT_S:g} s of requesting them")
        if clock() >= kick_from:
            kick()
        try:
            async with asyncio.timeout(KICK_PERIOD_S):
                await arrived.wait()
        except TimeoutError:
            pass
