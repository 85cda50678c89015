"""CommandSender against a vehicle peer written in plain pymavlink (mavutil), over real loopback UDP.

The peer runs in a thread and answers by command id. Plain asyncio: asyncio.run inside each test.
"""
import asyncio
import os
import threading

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.commands import CommandDenied, CommandSender, CommandTimeout
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.transport import Partner

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

ARM, SET_MODE, CALIBRATE, LAND, TAKEOFF = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE,
                                           M.MAV_CMD_PREFLIGHT_CALIBRATION, M.MAV_CMD_NAV_LAND,
                                           M.MAV_CMD_NAV_TAKEOFF)
APP_IDS = (245, 190)


class VehiclePeer(threading.Thread):
    """sysid 1 / compid 1. ARM: ACCEPTED; DO_SET_MODE: TEMPORARILY_REJECTED; PREFLIGHT_CALIBRATION: IN_PROGRESS
    10 %, 60 %, then ACCEPTED; NAV_LAND: never answered; NAV_TAKEOFF: answered from the second attempt on, after
    an ACK addressed to somebody else. Records (command, confirmation) of everything it receives."""

    def __init__(self, app_port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{app_port}", source_system=1, source_component=1,
                                               dialect="common")
        self.received: list[tuple[int, int]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        mav = self.conn.mav
        mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 1, 0, M.MAV_STATE_STANDBY)
        while not self.stop.is_set():
            cmd = self.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if cmd is None:
                continue
            self.received.append((cmd.command, cmd.confirmation))
            to = dict(target_system=cmd.get_srcSystem(), target_component=cmd.get_srcComponent())
            if cmd.command == ARM:
                mav.command_ack_send(ARM, M.MAV_RESULT_ACCEPTED, **to)
            elif cmd.command == SET_MODE:
                mav.command_ack_send(SET_MODE, M.MAV_RESULT_TEMPORARILY_REJECTED, **to)
            elif cmd.command == CALIBRATE:
                for progress in (10, 60):
                    mav.command_ack_send(CALIBRATE, M.MAV_RESULT_IN_PROGRESS, progress=progress, **to)
                mav.command_ack_send(CALIBRATE, M.MAV_RESULT_ACCEPTED, **to)
            elif cmd.command == TAKEOFF:
                mav.command_ack_send(TAKEOFF, M.MAV_RESULT_ACCEPTED, target_system=99, target_component=1)
                if cmd.confirmation >= 1:
                    mav.command_ack_send(TAKEOFF, M.MAV_RESULT_ACCEPTED, **to)


async def with_peer(body, **sender_kw):
    """Bind the app side, start the peer, wait for its heartbeat, run body(sender, peer) with a receive loop."""
    app = await MavConnection.open("udpin:127.0.0.1:0", sysid=APP_IDS[0], compid=APP_IDS[1], partner=Partner.FIRST)
    peer = VehiclePeer(app.endpoint.local_address[1])
    sender = CommandSender(app.send, own_sysid=APP_IDS[0], own_compid=APP_IDS[1], **sender_kw)
    delivered = []

    async def receive_loop():
        while True:
            for item in await app.recv():
                if isinstance(item, M.MAVLink_command_ack_message):
                    delivered.append(sender.deliver(item))

    peer.start()
    try:
        (hb,) = await asyncio.wait_for(app.recv(), 5)        # the peer talks first, so the app knows where it is
        assert hb.get_type() == "HEARTBEAT"
        async with asyncio.TaskGroup() as tg:
            loop_task = tg.create_task(receive_loop())
            try:
                return await body(sender, peer), delivered
            finally:
                loop_task.cancel()
    finally:
        peer.stop.set()
        peer.join()
        peer.conn.close()
        app.close()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


def test_accepted_ack_is_returned():
    async def body(sender, peer):
        return await sender.send_command(ARM, [1])
    ack, delivered = run(with_peer(body))
    assert (ack.command, ack.result) == (ARM, M.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == APP_IDS
    assert delivered == [True]


def test_no_ack_retries_with_confirmation_then_times_out_naming_the_command():
    async def body(sender, peer):
        with pytest.raises(CommandTimeout) as info:
            await sender.send_command(LAND)
        return info.value, list(peer.received)
    (error, received), _ = run(with_peer(body, timeout_s=0.05))
    assert str(error) == "MAV_CMD_NAV_LAND (21) to 1/1: no COMMAND_ACK after 3 attempts of 0.05 s"
    assert (error.command, error.target) == (LAND, (1, 1))
    assert received == [(LAND, 0), (LAND, 1), (LAND, 2)]


def test_in_progress_reports_progress_and_keeps_waiting():
    async def body(sender, peer):
        progress = []
        ack = await sender.send_command(CALIBRATE, [0, 0, 0, 0, 1], on_progress=progress.append)
        return ack, progress
    (ack, progress), delivered = run(with_peer(body))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert progress == [10, 60]
    assert delivered == [True, True, True]


def test_denial_raises_with_the_result_name():
    async def body(sender, peer):
        with pytest.raises(CommandDenied) as info:
            await sender.send_command(SET_MODE, [1, 6, 0])
        return info.value
    error, _ = run(with_peer(body))
    assert error.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert error.result_name == "MAV_RESULT_TEMPORARILY_REJECTED"
    assert str(error) == "MAV_CMD_DO_SET_MODE (176) to 1/1: MAV_RESULT_TEMPORARILY_REJECTED"


def test_acks_for_others_are_ignored_and_a_retry_succeeds():
    async def body(sender, peer):
        ack = await sender.send_command(TAKEOFF)
        return ack, list(peer.received)
    (ack, received), delivered = run(with_peer(body, timeout_s=0.3))
    assert ack.target_system == APP_IDS[0]
    assert received[:2] == [(TAKEOFF, 0), (TAKEOFF, 1)]
    assert delivered[0] is False and True in delivered


def test_concurrent_commands_each_get_their_own_ack():
    async def body(sender, peer):
        return await asyncio.gather(sender.send_command(ARM, [1]), sender.send_command(ARM, [0]),
                                    sender.send_command(CALIBRATE))
    acks, _ = run(with_peer(body))
    assert [a.command for a in acks] == [ARM, ARM, CALIBRATE]


def test_deliver_matches_only_pending_commands_from_the_target():
    sender = CommandSender(lambda msg: None, own_sysid=245, own_compid=190)
    stray = mm.command_ack(ARM, M.MAV_RESULT_ACCEPTED, target_system=245, target_component=190)
    assert not sender.deliver(stray)                # nothing in flight
