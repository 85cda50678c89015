"""The flight's commands to the vehicle (offboard.flight.vehicle_commands), driven directly: the COMMAND_LONGs it sends
and the real COMMAND_ACKs of a vehicle answering through the MAVLink codec (mavlink_bridge.Link, no socket)."""
from __future__ import annotations

import asyncio

import pytest

from mavlink_bridge import Link, mavlink, messages
from mavlink_bridge.px4 import CLIENT_COMPID, CLIENT_SYSID
from offboard.flight.core.flight_types import Cause, FlightError
from offboard.flight.core.sequencer import VehicleStatus
from offboard.flight.vehicle_commands import VehicleCommands

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def flown(result: int | None, *, quick: bool = False, texts=(), lockstep: bool = True) -> tuple[list, Exception | None]:
    """Send ARM to vehicle 1/1, which answers every attempt with `result` (None: never); (sent, error)."""
    async def scenario():
        sent: list = []
        status = VehicleStatus()
        status.texts.extend(texts)
        loop = asyncio.get_running_loop()
        vehicle, app = Link(1, 1), Link(CLIENT_SYSID, CLIENT_COMPID)

        def send(msg) -> None:
            sent.append(msg)
            if result is not None:
                ack = messages.command_ack(msg.command, result, target_system=CLIENT_SYSID,
                                           target_component=CLIENT_COMPID)
                loop.call_soon(commands.deliver, app.receive_datagram(vehicle.encode(ack))[0])
        commands = VehicleCommands(send, lockstep, status)
        try:
            await commands.send((1, 1), ARM, [1], "arming", quick=quick)
        except FlightError as exc:
            return sent, exc
        return sent, None
    return asyncio.run(scenario())


def test_an_accepted_command_is_sent_once_to_the_vehicle():
    sent, error = flown(mavlink.MAV_RESULT_ACCEPTED)
    assert error is None and len(sent) == 1
    assert (sent[0].command, sent[0].param1, sent[0].target_system, sent[0].target_component) == (ARM, 1.0, 1, 1)


def test_a_denied_command_is_one_line_quoting_what_the_vehicle_said_last():
    sent, error = flown(mavlink.MAV_RESULT_DENIED, texts=["Preflight Fail: ekf", "Arming denied: not ready"])
    assert isinstance(error, FlightError) and error.cause is Cause.REFUSED and len(sent) == 1
    text = str(error)
    assert text.startswith("arming failed: ") and f" = {mavlink.MAV_RESULT_DENIED}" in text
    assert text.endswith(" (vehicle: Arming denied: not ready)")


@pytest.mark.parametrize("quick, attempts", [(True, 1), (False, 3)])
def test_an_unanswered_command_is_retried_unless_quick(quick, attempts):
    sent, error = flown(None, quick=quick)              # lockstep: 3 attempts of 0.5 s (link_setup)
    assert isinstance(error, FlightError) and error.cause is Cause.REFUSED
    assert [m.confirmation for m in sent] == list(range(attempts))
