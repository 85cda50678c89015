"""COMMAND_LONG with retries and COMMAND_ACK matching, as MAVSDK's MavlinkCommandSender does it (asyncio).

The sender owns no socket: it sends through the callable it is given (e.g. `MavConnection.send`) and the app's
receive loop hands it every COMMAND_ACK with `deliver(ack)`.

Rules (MAVSDK `src/mavsdk/core/mavlink_command_sender.cpp`, MAVLink command protocol):
  - an ACK matches when its command id is ours, it comes from the target (sysid/compid; a target of 0 matches
    any), and its target_system / target_component are our ids or 0;
  - no ACK within COMMAND_ACK_TIMEOUT_S: send again, with `confirmation` incremented (0, 1, 2, ...), up to
    COMMAND_RETRIES attempts in all, then CommandTimeout;
  - IN_PROGRESS: the target has the command, so no more retransmissions; keep waiting, up to `timeout_s *
    attempts` after each progress update (MAVSDK raises its timeout to retries x timeout the same way);
  - ACCEPTED returns the ACK; any other result raises CommandDenied with the MAV_RESULT name.
One command per (command id, target) is in flight at a time; a second caller waits for the first to finish.
"""
from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from mavlink_bridge.codec import MAVLinkMessage, command_name, mavlink, result_name
from mavlink_bridge.messages import command_long
from mavlink_bridge.px4 import COMMAND_ACK_TIMEOUT_S, COMMAND_RETRIES, PX4_COMPID, PX4_SYSID

CommandAck = mavlink.MAVLink_command_ack_message


class CommandError(Exception):
    """A command that did not succeed; `command`, `target` name it."""

    def __init__(self, message: str, command: int, target: tuple[int, int]):
        super().__init__(message)
        self.command = command
        self.target = target


class CommandTimeout(CommandError):
    """No final COMMAND_ACK arrived."""


class CommandDenied(CommandError):
    """The target answered with a result other than ACCEPTED; `result`, `result_name`, `ack` say which."""

    def __init__(self, message: str, command: int, target: tuple[int, int], ack: CommandAck):
        super().__init__(message, command, target)
        self.ack = ack
        self.result = ack.result
        self.result_name = result_name(ack.result)


@dataclass
class _InFlight:
    target: tuple[int, int]
    acks: asyncio.Queue = field(default_factory=asyncio.Queue)


class CommandSender:
    """Sends COMMAND_LONG and waits for the matching COMMAND_ACK."""

    def __init__(self, send: Callable[[MAVLinkMessage], Any], *, own_sysid: int, own_compid: int,
                 timeout_s: float = COMMAND_ACK_TIMEOUT_S, attempts: int = COMMAND_RETRIES):
        if attempts < 1 or timeout_s <= 0:
            raise ValueError(f"need attempts >= 1 and timeout_s > 0, got {attempts} and {timeout_s}")
        self._send = send
        self.own_ids = (own_sysid, own_compid)
        self.timeout_s = timeout_s
        self.attempts = attempts
        self._in_flight: dict[int, list[_InFlight]] = {}           # by command id
        self._locks: dict[tuple[int, int, int], asyncio.Lock] = {}

    def deliver(self, ack: CommandAck) -> bool:
        """Hand over a received COMMAND_ACK; True when it matched a command in flight (else it is ignored)."""
        if ack.target_system not in (0, self.own_ids[0]) or ack.target_component not in (0, self.own_ids[1]):
            return False
        source = (ack.get_srcSystem(), ack.get_srcComponent())
        for flight in self._in_flight.get(ack.command, ()):
            if all(want in (0, got) for want, got in zip(flight.target, source)):
                flight.acks.put_nowait(ack)
                return True
        return False

    async def send_command(self, command: int, params: Sequence[float] = (), *, target_system: int = PX4_SYSID,
                           target_component: int = PX4_COMPID,
                           on_progress: Callable[[int], Any] | None = None) -> CommandAck:
        """Send `command` with up to 7 params and return its ACCEPTED ACK; CommandDenied / CommandTimeout otherwise.

        `on_progress(percent)` is called for each IN_PROGRESS ACK (percent 255 = unknown, as in common.xml).
        """
        target = (target_system, target_component)
        lock = self._locks.setdefault((command, *target), asyncio.Lock())
        async with lock:
            flight = _InFlight(target)
            self._in_flight.setdefault(command, []).append(flight)
            try:
                return await self._run(command, params, flight, on_progress)
            finally:
                self._in_flight[command].remove(flight)

    async def _run(self, command: int, params: Sequence[float], flight: _InFlight,
                   on_progress: Callable[[int], Any] | None) -> CommandAck:
        loop = asyncio.get_running_loop()
        name = f"{command_name(command)} ({command}) to {flight.target[0]}/{flight.target[1]}"
        for attempt in range(self.attempts):
            self._send(command_long(command, params, target_system=flight.target[0],
                                    target_component=flight.target[1], confirmation=attempt))
            deadline = loop.time() + self.timeout_s
            in_progress = None
            while (ack := await _next_ack(flight.acks, deadline)) is not None:
                if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                    in_progress = ack.progress
                    if on_progress is not None:
                        on_progress(ack.progress)
                    deadline = loop.time() + self.timeout_s * self.attempts
                    continue
                if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                    return ack
                raise CommandDenied(f"{name}: {result_name(ack.result)}", command, flight.target, ack)
            if in_progress is not None:
                raise CommandTimeout(f"{name}: no COMMAND_ACK for {self.timeout_s * self.attempts:g} s after "
                                     f"IN_PROGRESS ({in_progress} %)", command, flight.target)
        raise CommandTimeout(f"{name}: no COMMAND_ACK after {self.attempts} attempts of {self.timeout_s:g} s",
                             command, flight.target)


async def _next_ack(acks: asyncio.Queue, deadline: float) -> CommandAck | None:
    """The next delivered ACK, or None once the loop clock passes `deadline`."""
    try:
        async with asyncio.timeout_at(deadline):
            return await acks.get()
    except TimeoutError:
        return None
