"""The CONFIGURE steps and the wait for the vehicle (offboard.flight.link_setup), driven directly: the commands they send,
the kicks, the lines and the one-line errors. The app's command path is replaced by a function that answers as
a vehicle would (the real path over UDP: tests/test_offboard_flight.py); the clock is injected."""
from __future__ import annotations

import asyncio
import itertools

import pytest

from mavlink_bridge import mavlink
from offboard.flight import link_setup
from offboard.flight.core.flight_types import Cause, FlightError
from offboard.flight.link_setup import (LOCKSTEP_KICK_AFTER_S, TELEMETRY_TIMEOUT_S, UNUSED_STREAMS, request_telemetry,
                                        wait_for_telemetry, wait_for_vehicle)

INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


def vehicle_without(*missing: int):
    """A command function: SET_MESSAGE_INTERVAL is refused for the message ids in `missing`; the requests kept."""
    asked: list[tuple[int, float]] = []

    async def command(cmd, params, what) -> None:
        assert cmd == INTERVAL
        asked.append((params[0], params[1]))
        if params[0] in missing:
            raise FlightError(Cause.REFUSED, f"{what or 'stopping a stream'} failed: MAV_RESULT_FAILED")
    return command, asked


def test_the_telemetry_is_requested_at_the_control_rate_and_the_unused_streams_are_stopped():
    command, asked = vehicle_without(*UNUSED_STREAMS[:3])          # streams it does not have: nothing to stop
    lines = []
    asyncio.run(request_telemetry(command, lambda text, level: lines.append(text), 250.0))
    assert asked[:3] == [(mavlink.MAVLINK_MSG_ID_ODOMETRY, 4000.0), (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 4000.0),
                         (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e5)]
    assert asked[3:] == [(msg_id, -1) for msg_id in UNUSED_STREAMS] and lines == []


def test_a_refused_landed_state_is_a_warning_and_a_refused_odometry_ends_the_flight():
    command, _ = vehicle_without(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
    lines = []
    asyncio.run(request_telemetry(command, lambda text, level: lines.append((level, text)), 250.0))
    assert lines == [("WARN", "requesting EXTENDED_SYS_STATE failed: MAV_RESULT_FAILED; landing is detected from "
                              "the disarm instead")]
    command, _ = vehicle_without(mavlink.MAVLINK_MSG_ID_ODOMETRY)
    with pytest.raises(FlightError, match="^requesting ODOMETRY at 250 Hz failed") as err:
        asyncio.run(request_telemetry(command, lambda text, level: None, 250.0))
    assert err.value.cause is Cause.REFUSED


def test_a_lockstep_plant_is_kicked_only_once_its_first_telemetry_had_time_to_arrive():
    async def scenario() -> list[float]:
        arrived, now, kicks = asyncio.Event(), itertools.count(0.0, 0.5), []
        t = [0.0]

        def clock() -> float:
            t[0] = next(now)
            return t[0]

        def kick() -> None:
            kicks.append(t[0])
            if len(kicks) == 2:
                arrived.set()              # the plant answers the second idle setpoint
        await wait_for_telemetry(arrived, kick, lockstep=True, clock=clock)
        return kicks

    kicks = asyncio.run(scenario())
    assert len(kicks) == 2 and min(kicks) >= LOCKSTEP_KICK_AFTER_S


def test_no_telemetry_is_a_one_line_error():
    arrived, now = asyncio.Event(), itertools.count(0.0, TELEMETRY_TIMEOUT_S / 2)
    with pytest.raises(FlightError) as err:
        asyncio.run(wait_for_telemetry(arrived, lambda: None, lockstep=False, clock=lambda: next(now)))
    assert err.value.cause is Cause.NO_VEHICLE
    assert str(err.value) == f"no telemetry: ODOMETRY and HIGHRES_IMU not received within {TELEMETRY_TIMEOUT_S:g} s " \
                             f"of requesting them"


def test_the_wait_for_the_vehicle_says_it_waits_and_ends_in_one_line(monkeypatch):
    monkeypatch.setattr(link_setup, "CONNECT_NOTICE_PERIOD_S", 0.01)
    lines: list[str] = []
    with pytest.raises(FlightError) as err:
        asyncio.run(wait_for_vehicle(asyncio.Event(), "udpin:127.0.0.1:14540", 1.0, lines.append))
    assert err.value.cause is Cause.NO_VEHICLE
    assert str(err.value) == ("no vehicle on udpin:127.0.0.1:14540: no HEARTBEAT from an autopilot within 1 s "
                              "(expected PX4 or `sitl-plant` sending to this port)")
    assert lines and lines[0] == ("waiting for the vehicle's heartbeat on udpin:127.0.0.1:14540 (sitl-plant may still "
                                  "be compiling) ... 0 s of 1 s; Ctrl-C stops")
    seen = asyncio.Event()
    seen.set()
    asyncio.run(wait_for_vehicle(seen, "udpin:127.0.0.1:14540", 1.0, lines.append))     # heard: no wait
