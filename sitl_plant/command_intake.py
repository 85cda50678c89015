"""Commands as the plant decodes them, without I/O or state of its own: COMMAND_LONG / COMMAND_INT parameters ->
the commander's event (arm, mode, take-off, land, return), a `NavigatorCommand` for those the commander and the
navigator answer together (mission start, go-to, mission item, land start, speed: `VehicleCore.navigator_command`),
or the answer of PX4's mavlink module (mavlink_receiver.cpp) for the commands it handles itself (message intervals,
requested messages, capabilities, home).

`sitl_plant.server` routes a command here, checks the link may carry it, and sends what comes back.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from mavlink_bridge import messages, px4
from mavlink_bridge.codec import mavlink as M
from sitl_plant import commander, telemetry
from sitl_plant.telemetry import Snapshot, StreamScheduler

# Commands the navigator and the commander answer together (VehicleCore.navigator_command).
NAVIGATOR_COMMANDS = frozenset({M.MAV_CMD_MISSION_START, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_SET_MISSION_CURRENT,
                                M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_CHANGE_SPEED})
INT32_UNSET = 2 ** 31 - 1          # COMMAND_INT x / y: INT32_MAX means "not given" (MAVLink)
GLOBAL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
RELATIVE_FRAMES = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})


@dataclass(frozen=True)
class NavigatorCommand:
    """A command for `VehicleCore.navigator_command` (its parameters as COMMAND_LONG's param1..7)."""
    command: int
    params: tuple


def command_int_params(msg, home_alt_amsl_m: float) -> tuple:
    """COMMAND_INT's fields as the seven parameters of the same command in COMMAND_LONG, as PX4's receiver turns
    it into a vehicle command: in the global frames x, y [degE7] -> param5, param6 [deg] (INT32_MAX: NaN, "not
    given") and z -> param7 AMSL [m] (a relative altitude gets home's altitude added); other frames as they are."""
    x, y, z = float(msg.x), float(msg.y), msg.z
    if msg.frame in GLOBAL_FRAMES:
        x = x * 1e-7 if msg.x != INT32_UNSET else math.nan
        y = y * 1e-7 if msg.y != INT32_UNSET else math.nan
        if msg.frame in RELATIVE_FRAMES and math.isfinite(z):
            z += home_alt_amsl_m
    return msg.param1, msg.param2, msg.param3, msg.param4, x, y, z


def as_int(value: float) -> int | None:
    """C's lroundf (halves away from zero, as PX4 reads integer command params), None if not finite or huge
    (fuzzed commands carry NaN and 1e38)."""
    if not math.isfinite(value) or abs(value) > 2 ** 31:
        return None
    return int(math.copysign(math.floor(abs(value) + 0.5), value))


def commander_event(command: int, p: tuple):
    """The commander event of a command, a NavigatorCommand, a Reply for a malformed one, or None (neither the
    commander's nor the navigator's)."""
    if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
        action = as_int(p[0])
        if action not in (0, 1):
            return commander.Reply(M.MAV_RESULT_UNSUPPORTED,
                             (commander.StatusText(M.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}"),))
        force = as_int(p[1]) == px4.ARM_FORCE_MAGIC
        return commander.Arm(force) if action == 1 else commander.Disarm(force)
    if command == M.MAV_CMD_DO_SET_MODE:
        base, main, sub = as_int(p[0]), as_int(p[1]), as_int(p[2])
        if None in (base, main, sub):
            return commander.Reply(M.MAV_RESULT_DENIED, (commander.StatusText(M.MAV_SEVERITY_CRITICAL, "Unsupported mode"),))
        return commander.SetMode(base & 0xFF, main & 0xFF, sub & 0xFF)
    if command == M.MAV_CMD_NAV_TAKEOFF:
        return commander.Takeoff()
    if command == M.MAV_CMD_NAV_LAND:
        return commander.Land()
    if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:          # PX4's commander: the user's switch to Return
        return commander.SetMode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4.MainMode.AUTO, px4.AutoSubMode.RTL)
    if command in NAVIGATOR_COMMANDS:
        return NavigatorCommand(command, tuple(p))
    return None


def mavlink_command(command: int, p: tuple, streams: StreamScheduler, t: float, uid: int,
                    snap: Callable[[], Snapshot]) -> tuple[int, list, tuple[str, ...]]:
    """Commands the mavlink module answers itself (mavlink_receiver.cpp): (result, messages to send after the ACK,
    warning texts to send after them) for the link whose streams are `streams`, at simulated time `t` [s]."""
    if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        msgid = as_int(p[0])
        return (M.MAV_RESULT_FAILED if msgid is None
                else streams.set_interval(msgid, p[1], t)), [], ()
    if command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        msgid = as_int(p[0])
        if msgid is None or not 0 <= msgid <= 0xFFFF:        # MESSAGE_INTERVAL.message_id is a uint16
            return M.MAV_RESULT_FAILED, [], ()
        return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(msgid, streams.interval_us(msgid))], ()
    if command == M.MAV_CMD_REQUEST_MESSAGE:
        msgid = as_int(p[0])
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_ACCEPTED, [telemetry.autopilot_version(uid)], ()
        if msgid == messages.MAVLINK_MSG_ID_PROTOCOL_VERSION:
            return M.MAV_RESULT_ACCEPTED, [messages.protocol_version()], ()
        if msgid in telemetry.BUILDERS:
            return M.MAV_RESULT_ACCEPTED, [telemetry.BUILDERS[msgid](snap())], ()
        return M.MAV_RESULT_FAILED, [], ()
    if command == M.MAV_CMD_REQUEST_PROTOCOL_VERSION:      # QGroundControl asks on connect
        return M.MAV_RESULT_ACCEPTED, [messages.protocol_version()], ()
    if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return M.MAV_RESULT_ACCEPTED, [telemetry.autopilot_version(uid)], ()
    if command == M.MAV_CMD_GET_HOME_POSITION:
        return M.MAV_RESULT_ACCEPTED, [telemetry.home_position(snap())], ()
    return M.MAV_RESULT_UNSUPPORTED, [], ()
