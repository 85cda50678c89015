"""PX4's mission protocol server (MavlinkMissionManager) for the plant, as a pure store: no socket, no clock.

The plant stores missions, fences and rally points and hands them back, so that a ground station's connect
sequence (QGroundControl requests all three lists), MAVProxy's `wp list` and an upload finish as against PX4
SITL; the mission in use is flown by `sitl_plant.navigator` (fences and rally points are stored, not enforced).
`on_change(mission_type, items)` is called when a list in use changes (an upload completes, a clear).

Items are validated as PX4's MavlinkMissionManager::parse_mavlink_mission_item takes them, and beyond it where an
item could not be sent back or flown (issue 28 item 9): the first invalid item ends the upload with a MISSION_ACK
naming the error, and the list in use stays as it was.

| item                                                        | MISSION_ACK                                  |
|-------------------------------------------------------------|----------------------------------------------|
| frame local (LOCAL_NED, LOCAL_ENU, ...) or any frame not below | MAV_MISSION_UNSUPPORTED_FRAME             |
| a global frame (GLOBAL, GLOBAL_RELATIVE_ALT, their _INT forms) with a command PX4 does not take as a positional item | MAV_MISSION_UNSUPPORTED |
| MAV_FRAME_MISSION with a command PX4 does not take as a "do" item | MAV_MISSION_UNSUPPORTED                |
| param1..param4 infinite (NaN is MAVLink's "unset" and passes) | MAV_MISSION_INVALID_PARAM1 .. _PARAM4      |
| global: latitude not finite or beyond +-90 deg, longitude beyond +-180 deg | MAV_MISSION_INVALID_PARAM5_X / _PARAM6_Y |
| global: altitude not finite or beyond +-100 km              | MAV_MISSION_INVALID_PARAM7                   |
| MAV_FRAME_MISSION: x / y / z infinite                        | MAV_MISSION_INVALID_PARAM5_X / 6_Y / 7      |
| a DO_JUMP to an index outside int16 (PX4 stores it wrapped)  | MAV_MISSION_INVALID_PARAM1                   |

`MissionStore.handle(msg)` takes one decoded mission message and returns the messages to send back, addressed
to the sender:

| message                        | state                | reply                                             |
|--------------------------------|----------------------|---------------------------------------------------|
| MISSION_REQUEST_LIST(type)     | any                  | MISSION_COUNT(n, type)                            |
| MISSION_REQUEST_INT(seq, type) | seq < n              | MISSION_ITEM_INT(seq)                             |
| MISSION_REQUEST(seq, type)     | seq < n              | MISSION_ITEM(seq) (the deprecated float form)     |
| MISSION_REQUEST*(seq, type)    | seq >= n             | MISSION_ACK(INVALID_SEQUENCE)                     |
| MISSION_COUNT(0, type)         | any                  | list cleared, MISSION_ACK(ACCEPTED)               |
| MISSION_COUNT(n, type)         | n over the bound     | MISSION_ACK(NO_SPACE)                             |
| MISSION_COUNT(n, type)         | any                  | upload starts: MISSION_REQUEST_INT(0)             |
| MISSION_ITEM_INT / ITEM(seq)   | uploading, invalid   | MISSION_ACK(the error above), upload ended        |
| MISSION_ITEM_INT / ITEM(seq)   | uploading, seq next  | MISSION_REQUEST_INT(seq + 1), or after the last:  |
|                                |                      | list replaced, MISSION_ACK(ACCEPTED)              |
| MISSION_ITEM_INT / ITEM(seq)   | uploading, seq other | MISSION_REQUEST_INT(next) again (PX4 re-requests) |
| MISSION_ITEM_INT / ITEM        | not uploading        | nothing (PX4 ignores it)                          |
| MISSION_CLEAR_ALL(type)        | any                  | list(s) cleared, MISSION_ACK(ACCEPTED)            |
| MISSION_ACK                    | any                  | nothing (the end of a download)                   |

A new MISSION_COUNT restarts an upload under way; the list in use changes only when an upload completes.
MISSION_CLEAR_ALL with MAV_MISSION_TYPE_ALL clears all three lists, as PX4 does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from mavlink_bridge.codec import mavlink

M = mavlink
# Commands parse_mavlink_mission_item takes with a global position (PX4 v1.14) and in MAV_FRAME_MISSION.
POSITION_COMMANDS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI,
    M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND, M.MAV_CMD_CONDITION_GATE,
    M.MAV_CMD_NAV_FENCE_RETURN_POINT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_RALLY_POINT})
MISSION_FRAME_COMMANDS = frozenset({
    M.MAV_CMD_DO_JUMP, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER,
    M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_TRIGGER_CONTROL,
    M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL,
    M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_SET_CAMERA_FOCUS, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    M.MAV_CMD_OBLIQUE_SURVEY, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE,
    M.MAV_CMD_DO_VTOL_TRANSITION, M.MAV_CMD_NAV_DELAY, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_CONDITION_DELAY,
    M.MAV_CMD_CONDITION_DISTANCE, M.MAV_CMD_DO_SET_ACTUATOR})
GLOBAL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                           M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
MAX_ALTITUDE_M = 100_000.0        # beyond this no altitude is meant (and z must survive the float32 round trip)
INVALID_PARAMS = (M.MAV_MISSION_INVALID_PARAM1, M.MAV_MISSION_INVALID_PARAM2, M.MAV_MISSION_INVALID_PARAM3,
                  M.MAV_MISSION_INVALID_PARAM4)
TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)
# Our bounds on the stored lists (a ground station asking for more gets NO_SPACE, as from PX4's dataman when
# full): PX4's own limits depend on its dataman build; these are far above what a test flight uploads.
MAX_ITEMS = {M.MAV_MISSION_TYPE_MISSION: 500, M.MAV_MISSION_TYPE_FENCE: 64, M.MAV_MISSION_TYPE_RALLY: 8}


@dataclass(frozen=True)
class Item:
    """One stored mission item, in MISSION_ITEM_INT's fields (x, y: lat/lon [degE7], or the raw integers of a
    MAV_FRAME_MISSION item)."""

    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class _Upload:
    mission_type: int
    count: int
    items: list[Item] = field(default_factory=list)


class MissionStore:
    """The three lists and at most one upload under way (PX4 serves one transfer at a time)."""

    def __init__(self, on_change: Callable[[int, list[Item]], None] | None = None) -> None:
        self.lists: dict[int, list[Item]] = {t: [] for t in TYPES}
        self._upload: _Upload | None = None
        self.on_change = on_change

    def _replace(self, mission_type: int, items: list[Item]) -> None:
        self.lists[mission_type] = items
        if self.on_change is not None:
            self.on_change(mission_type, items)

    def handle(self, msg) -> list:
        """The replies to one mission message (addressed to its sender), or [] for none."""
        kind = msg.get_type()
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        if kind != "MISSION_CLEAR_ALL" and mission_type not in TYPES and kind != "MISSION_ACK":
            return [_ack(to, mission_type, M.MAV_MISSION_UNSUPPORTED)]
        if kind == "MISSION_REQUEST_LIST":
            return [M.MAVLink_mission_count_message(*to, len(self.lists[mission_type]), mission_type)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return [self._item(to, msg.seq, mission_type, as_int=kind == "MISSION_REQUEST_INT")]
        if kind == "MISSION_COUNT":
            return self._start_upload(to, msg.count, mission_type)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._receive_item(to, msg, mission_type, as_int=kind == "MISSION_ITEM_INT")
        if kind == "MISSION_CLEAR_ALL":
            return self._clear(to, mission_type)
        return []

    def _item(self, to, seq: int, mission_type: int, *, as_int: bool):
        items = self.lists[mission_type]
        if not 0 <= seq < len(items):
            return _ack(to, mission_type, M.MAV_MISSION_INVALID_SEQUENCE)
        it = items[seq]
        if as_int:
            return M.MAVLink_mission_item_int_message(*to, seq, it.frame, it.command, it.current, it.autocontinue,
                                                      *it.params, it.x, it.y, it.z, mission_type)
        scale = 1e-7 if it.frame in GLOBAL_FRAMES else 1.0
        return M.MAVLink_mission_item_message(*to, seq, it.frame, it.command, it.current, it.autocontinue,
                                              *it.params, it.x * scale, it.y * scale, it.z, mission_type)

    def _start_upload(self, to, count: int, mission_type: int) -> list:
        if count > MAX_ITEMS[mission_type]:
            self._upload = None
            return [_ack(to, mission_type, M.MAV_MISSION_NO_SPACE)]
        if count == 0:
            self._upload = None
            self._replace(mission_type, [])
            return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]
        self._upload = _Upload(mission_type, count)
        return [M.MAVLink_mission_request_int_message(*to, 0, mission_type)]

    def _receive_item(self, to, msg, mission_type: int, *, as_int: bool) -> list:
        up = self._upload
        if up is None or mission_type != up.mission_type:
            return []
        if msg.seq != len(up.items):
            return [M.MAVLink_mission_request_int_message(*to, len(up.items), up.mission_type)]
        error = item_error(msg, as_int=as_int)
        if error is not None:
            self._upload = None                      # PX4 ends the transfer on the first bad item
            return [_ack(to, mission_type, error)]
        if as_int or msg.frame == M.MAV_FRAME_MISSION:
            x, y = (msg.x, msg.y) if as_int else (_int_or_0(msg.x), _int_or_0(msg.y))
        else:
            x, y = round(msg.x * 1e7), round(msg.y * 1e7)
        up.items.append(Item(msg.frame, msg.command, msg.current, msg.autocontinue,
                             (msg.param1, msg.param2, msg.param3, msg.param4), x, y, msg.z))
        if len(up.items) < up.count:
            return [M.MAVLink_mission_request_int_message(*to, len(up.items), up.mission_type)]
        self._upload = None
        self._replace(up.mission_type, up.items)
        return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]

    def _clear(self, to, mission_type: int) -> list:
        if mission_type == M.MAV_MISSION_TYPE_ALL:
            cleared = TYPES
        elif mission_type in TYPES:
            cleared = (mission_type,)
        else:
            return [_ack(to, mission_type, M.MAV_MISSION_UNSUPPORTED)]
        for t in cleared:
            self._replace(t, [])
        if self._upload is not None and self._upload.mission_type in cleared:
            self._upload = None
        return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]


def item_error(msg, *, as_int: bool) -> int | None:
    """The MAV_MISSION_RESULT error of one uploaded item (the module docstring's table), or None if valid."""
    frame, command = msg.frame, msg.command
    if frame in GLOBAL_FRAMES:
        if command not in POSITION_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
    elif frame == M.MAV_FRAME_MISSION:
        if command not in MISSION_FRAME_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
    else:
        return M.MAV_MISSION_UNSUPPORTED_FRAME
    for k, value in enumerate((msg.param1, msg.param2, msg.param3, msg.param4)):
        if math.isinf(value):
            return INVALID_PARAMS[k]
    if command == M.MAV_CMD_DO_JUMP and not (math.isfinite(msg.param1) and -2 ** 15 <= msg.param1 < 2 ** 15):
        return M.MAV_MISSION_INVALID_PARAM1
    if frame == M.MAV_FRAME_MISSION:
        for value, error in ((msg.x, M.MAV_MISSION_INVALID_PARAM5_X), (msg.y, M.MAV_MISSION_INVALID_PARAM6_Y),
                             (msg.z, M.MAV_MISSION_INVALID_PARAM7)):
            if math.isinf(value) or (error != M.MAV_MISSION_INVALID_PARAM7 and abs(value) >= 2 ** 31):
                return error                  # NaN is "unset" (stored as 0 in the integer fields)
        return None
    lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if as_int else (msg.x, msg.y)
    if not (math.isfinite(lat) and abs(lat) <= 90.0):
        return M.MAV_MISSION_INVALID_PARAM5_X
    if not (math.isfinite(lon) and abs(lon) <= 180.0):
        return M.MAV_MISSION_INVALID_PARAM6_Y
    if not (math.isfinite(msg.z) and abs(msg.z) <= MAX_ALTITUDE_M):
        return M.MAV_MISSION_INVALID_PARAM7
    return None


def _int_or_0(value: float) -> int:
    return round(value) if math.isfinite(value) else 0


def _ack(to, mission_type: int, result: int):
    return M.MAVLink_mission_ack_message(*to, result, mission_type)
