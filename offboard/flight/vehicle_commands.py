"""The flight's commands to the vehicle (COMMAND_LONG, answered by COMMAND_ACK; mavlink_bridge.commands does the
retries and the matching). Each is retried `link_setup.command_attempts` times, or tried once (`quick`: the
vehicle may be lost, and the shutdown must not wait on it); a refusal or silence is one FlightError(REFUSED) line
that quotes what the vehicle said last."""
from __future__ import annotations

from collections.abc import Callable, Sequence

from mavlink_bridge import CommandDenied, CommandError, CommandSender, CommandTimeout
from mavlink_bridge.px4 import CLIENT_COMPID, CLIENT_SYSID
from offboard.flight.core.flight_types import Cause, FlightError
from offboard.flight.core.sequencer import VehicleStatus
from offboard.flight.link_setup import command_attempts


# A signed vehicle drops unsigned commands without an answer (PX4 and the plant alike), so silence is all an app
# without the key gets: say why.
SIGNING_HINT = ("; the vehicle signs its messages (MAVLink 2 signing) and ignores unsigned commands: give "
                "--signing-key with its key")


class VehicleCommands:
    """`send` a command to the vehicle and wait for ACCEPTED; `deliver` each COMMAND_ACK that comes in."""

    def __init__(self, send: Callable[[object], None], lockstep: bool, status: VehicleStatus) -> None:
        self.status = status                  # its last STATUSTEXTs are quoted in a refusal
        self.vehicle_signs = False            # the vehicle's frames are signed and we have no key (the app sets it)
        self._retried = CommandSender(send, own_sysid=CLIENT_SYSID, own_compid=CLIENT_COMPID,
                                      attempts=command_attempts(lockstep))
        self._once = CommandSender(send, own_sysid=CLIENT_SYSID, own_compid=CLIENT_COMPID, attempts=1)

    async def send(self, target: tuple[int, int], command: int, params: Sequence[float], what: str, *,
                   quick: bool = False) -> None:
        """`command` to `target` (system, component); FlightError(REFUSED) "`what` failed: ..." unless ACCEPTED."""
        sender = self._once if quick else self._retried
        try:
            await sender.send_command(command, params, target_system=target[0], target_component=target[1])
        except CommandError as exc:
            code = f" = {exc.result}" if isinstance(exc, CommandDenied) else ""
            said = f" (vehicle: {self.status.texts[-1]})" if self.status.texts else ""
            hint = SIGNING_HINT if self.vehicle_signs and isinstance(exc, CommandTimeout) else ""
            raise FlightError(Cause.REFUSED, f"{what} failed: {exc}{code}{said}{hint}") from None

    def deliver(self, ack) -> None:
        if not self._retried.deliver(ack):
            self._once.deliver(ack)
