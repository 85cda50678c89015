"""PX4's mission protocol server (MavlinkMissionManager) for the plant, as a pure store: no socket, no clock.

The plant stores missions, fences and rally points and hands them back, so that a ground station's connect
sequence (QGroundControl requests all three lists), MAVProxy's `wp list` and an upload finish as against PX4
SITL. It never executes them (docs/sitl-plant.md, "Missions"): MAV_CMD_MISSION_START is denied by the server.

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

from dataclasses import dataclass, field

from mavlink_bridge.codec import mavlink

M = mavlink
TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)
# Our bounds on the stored lists (a ground station asking for more gets NO_SPACE, as from PX4's dataman when
# full): PX4's own limits depend on its dataman build; these are far above what a test flight uploads.
MAX_ITEMS = {M.MAV_MISSION_TYPE_MISSION: 500, M.MAV_MISSION_TYPE_FENCE: 64, M.MAV_MISSION_TYPE_RALLY: 8}


@dataclass(frozen=True)
class Item:
    """One stored mission item, in MISSION_ITEM_INT's fields (x, y: lat/lon [degE7] or local [1e-4 m])."""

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

    def __init__(self) -> None:
        self.lists: dict[int, list[Item]] = {t: [] for t in TYPES}
        self._upload: _Upload | None = None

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
        scale = 1e-7 if _global(it.frame) else 1e-4
        return M.MAVLink_mission_item_message(*to, seq, it.frame, it.command, it.current, it.autocontinue,
                                              *it.params, it.x * scale, it.y * scale, it.z, mission_type)

    def _start_upload(self, to, count: int, mission_type: int) -> list:
        if count > MAX_ITEMS[mission_type]:
            self._upload = None
            return [_ack(to, mission_type, M.MAV_MISSION_NO_SPACE)]
        if count == 0:
            self._upload = None
            self.lists[mission_type] = []
            return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]
        self._upload = _Upload(mission_type, count)
        return [M.MAVLink_mission_request_int_message(*to, 0, mission_type)]

    def _receive_item(self, to, msg, mission_type: int, *, as_int: bool) -> list:
        up = self._upload
        if up is None or mission_type != up.mission_type:
            return []
        if msg.seq != len(up.items):
            return [M.MAVLink_mission_request_int_message(*to, len(up.items), up.mission_type)]
        if as_int:
            x, y = msg.x, msg.y
        else:
            scale = 1e7 if _global(msg.frame) else 1e4
            x, y = round(msg.x * scale), round(msg.y * scale)
        up.items.append(Item(msg.frame, msg.command, msg.current, msg.autocontinue,
                             (msg.param1, msg.param2, msg.param3, msg.param4), x, y, msg.z))
        if len(up.items) < up.count:
            return [M.MAVLink_mission_request_int_message(*to, len(up.items), up.mission_type)]
        self.lists[up.mission_type] = up.items
        self._upload = None
        return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]

    def _clear(self, to, mission_type: int) -> list:
        if mission_type == M.MAV_MISSION_TYPE_ALL:
            cleared = TYPES
        elif mission_type in TYPES:
            cleared = (mission_type,)
        else:
            return [_ack(to, mission_type, M.MAV_MISSION_UNSUPPORTED)]
        for t in cleared:
            self.lists[t] = []
        if self._upload is not None and self._upload.mission_type in cleared:
            self._upload = None
        return [_ack(to, mission_type, M.MAV_MISSION_ACCEPTED)]


def _ack(to, mission_type: int, result: int):
    return M.MAVLink_mission_ack_message(*to, result, mission_type)


def _global(frame: int) -> bool:
    """Is x/y of this frame latitude/longitude (scaled 1e7 in the INT form) rather than local metres (1e4)?"""
    return frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                     M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
