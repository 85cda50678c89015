"""Ground-station parity of `sitl-plant` with PX4 SITL (issue 18 item 2): the mission protocol, MAVLink FTP's
NAK and chunked STATUSTEXT, first as pure functions, then with pymavlink's mavutil as the ground station on the
plant's ground-station link, the plant a real process on real UDP."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge import messages as mm
from sitl_plant import missions
from sitl_plant.ftp import FTP_HEADER, ftp_reply
from tests.plant_harness import PlantProcess, command, wait_for

M = mavlink
TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)


def _from_gcs(msg, src=(255, 190)):
    """A message as a decoded one looks: packed and parsed by pymavlink, so its source ids are set."""
    mav = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mav.parse_char(msg.pack(mav))


def _waypoint(seq: int, lat_e7: int, alt_m: float):
    return M.MAVLink_mission_item_int_message(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                              0, 1, 0.0, 2.0, 0.0, float("nan"), lat_e7, 85_000_000, alt_m)


# --- pure: the mission store -----------------------------------------------------------------------------------------
def test_empty_lists_count_zero_with_their_type():
    store = missions.MissionStore()
    for t in TYPES:
        (reply,) = store.handle(_from_gcs(M.MAVLink_mission_request_list_message(1, 1, t)))
        assert (reply.get_type(), reply.count, reply.mission_type) == ("MISSION_COUNT", 0, t)
        assert (reply.target_system, reply.target_component) == (255, 190)


def test_upload_then_download_returns_the_items():
    store = missions.MissionStore()
    (req,) = store.handle(_from_gcs(M.MAVLink_mission_count_message(1, 1, 2, 0)))
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    (req,) = store.handle(_from_gcs(_waypoint(0, 473_977_000, 5.0)))
    assert req.seq == 1
    (req,) = store.handle(_from_gcs(_waypoint(0, 473_977_000, 5.0)))     # a repeat: the next one re-requested
    assert req.seq == 1
    (ack,) = store.handle(_from_gcs(_waypoint(1, 473_978_000, 7.5)))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", M.MAV_MISSION_ACCEPTED)
    (item,) = store.handle(_from_gcs(M.MAVLink_mission_request_int_message(1, 1, 1, 0)))
    assert (item.seq, item.x, item.y, item.z, item.command) == (1, 473_978_000, 85_000_000, 7.5,
                                                                M.MAV_CMD_NAV_WAYPOINT)
    (old,) = store.handle(_from_gcs(M.MAVLink_mission_request_message(1, 1, 0, 0)))   # the float form
    assert old.get_type() == "MISSION_ITEM" and old.x == pytest.approx(47.3977)
    (bad,) = store.handle(_from_gcs(M.MAVLink_mission_request_int_message(1, 1, 2, 0)))
    assert bad.type == M.MAV_MISSION_INVALID_SEQUENCE


def test_clear_all_and_limits():
    store = missions.MissionStore()
    store.handle(_from_gcs(M.MAVLink_mission_count_message(1, 1, 1, M.MAV_MISSION_TYPE_RALLY)))
    store.handle(_from_gcs(M.MAVLink_mission_item_int_message(1, 1, 0, 6, M.MAV_CMD_NAV_RALLY_POINT, 0, 1, 0, 0, 0,
                                                              0, 1, 2, 3.0, M.MAV_MISSION_TYPE_RALLY)))
    assert len(store.lists[M.MAV_MISSION_TYPE_RALLY]) == 1
    (ack,) = store.handle(_from_gcs(M.MAVLink_mission_clear_all_message(1, 1, M.MAV_MISSION_TYPE_ALL)))
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_ALL)
    assert all(not items for items in store.lists.values())
    (full,) = store.handle(_from_gcs(M.MAVLink_mission_count_message(1, 1, 65, M.MAV_MISSION_TYPE_FENCE)))
    assert full.type == M.MAV_MISSION_NO_SPACE
    assert store.handle(_from_gcs(_waypoint(0, 1, 1.0))) == []          # no upload under way: ignored


# --- pure: STATUSTEXT chunks and the FTP reply -----------------------------------------------------------------------
@pytest.mark.parametrize("n", [10, 50, 51, 100, 127, 200])
def test_statustext_chunks_reassemble(n):
    text = "".join(chr(ord("a") + i % 26) for i in range(n))
    chunks = mm.statustexts(text, severity=4, chunk_id=7)
    got = b"".join(_wire_text(c) for c in chunks).decode()
    assert got == text[:127]
    if n <= 50:
        assert len(chunks) == 1 and chunks[0].id == 0
    else:
        assert [c.chunk_seq for c in chunks] == list(range(len(chunks))) and {c.id for c in chunks} == {7}
        assert len(_wire_text(chunks[-1])) < 50                          # how a receiver knows the text ended


def _wire_text(msg) -> bytes:
    """The text field as a receiver decodes it (packed and parsed by pymavlink, NULs stripped)."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    text = mav.parse_char(msg.pack(mav)).text
    return text.encode() if isinstance(text, str) else text


def test_ftp_reply_naks_a_missing_file_and_acks_a_reset():
    open_ro = FTP_HEADER.pack(41, 0, 4, 18, 0, 0, 0) + b"@PARAM/param.pck\0"
    seq, _, opcode, size, req, _, _ = FTP_HEADER.unpack_from(nak := ftp_reply(open_ro))
    assert (seq, opcode, size, req, nak[12], len(nak)) == (42, 129, 1, 4, 10, 251)     # FileNotFound
    assert FTP_HEADER.unpack_from(ftp_reply(FTP_HEADER.pack(1, 0, 2, 0, 0, 0, 0)))[2] == 128   # ResetSessions
    assert ftp_reply(FTP_HEADER.pack(1, 0, 5, 0, 0, 0, 0))[12] == 4                      # ReadFile: no session
    assert ftp_reply(nak) is None and ftp_reply(b"\1\2") is None


def _upload(store, items, mission_type=M.MAV_MISSION_TYPE_MISSION):
    """Upload `items` into `store`; the last reply (MISSION_ACK or the next request)."""
    reply = store.handle(_from_gcs(M.MAVLink_mission_count_message(1, 1, len(items), mission_type)))
    for item in items:
        (reply,) = store.handle(_from_gcs(item))
        if reply.get_type() == "MISSION_ACK":
            break
    return reply


def _item(seq, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=M.MAV_CMD_NAV_WAYPOINT, params=(0, 1, 0, 0),
          x=473_977_420, y=85_455_940, z=5.0, as_int=True):
    cls = M.MAVLink_mission_item_int_message if as_int else M.MAVLink_mission_item_message
    return cls(1, 1, seq, frame, command, 0, 1, *params, x, y, z, M.MAV_MISSION_TYPE_MISSION)


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("bad, error", [
    (_item(1, frame=M.MAV_FRAME_LOCAL_NED, x=10**9), M.MAV_MISSION_UNSUPPORTED_FRAME),      # x = 1e5 m: local
    (_item(1, frame=M.MAV_FRAME_LOCAL_ENU), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (_item(1, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (_item(1, command=M.MAV_CMD_DO_CHANGE_SPEED), M.MAV_MISSION_UNSUPPORTED),                # a DO item, global
    (_item(1, frame=M.MAV_FRAME_MISSION), M.MAV_MISSION_UNSUPPORTED),                        # a waypoint, no position
    (_item(1, command=M.MAV_CMD_DO_FLIGHTTERMINATION, frame=M.MAV_FRAME_MISSION), M.MAV_MISSION_UNSUPPORTED),
    (_item(1, x=2_100_000_000), M.MAV_MISSION_INVALID_PARAM5_X),                              # latitude 210 deg
    (_item(1, y=-1_850_000_000), M.MAV_MISSION_INVALID_PARAM6_Y),                             # longitude -185 deg
    (_item(1, z=NAN), M.MAV_MISSION_INVALID_PARAM7),
    (_item(1, z=1e30), M.MAV_MISSION_INVALID_PARAM7),
    (_item(1, params=(INF, 1, 0, 0)), M.MAV_MISSION_INVALID_PARAM1),
    (_item(1, params=(0, -INF, 0, 0)), M.MAV_MISSION_INVALID_PARAM2),
    (_item(1, params=(0, 1, 0, INF)), M.MAV_MISSION_INVALID_PARAM4),
    (_item(1, x=215.0, y=8.5, as_int=False), M.MAV_MISSION_INVALID_PARAM5_X),                # the float form
    (_item(1, x=NAN, y=8.5, as_int=False), M.MAV_MISSION_INVALID_PARAM5_X),
    (_item(1, x=47.4, y=INF, as_int=False), M.MAV_MISSION_INVALID_PARAM6_Y),
    (_item(1, frame=M.MAV_FRAME_MISSION, command=M.MAV_CMD_DO_JUMP, params=(70000, 1, 0, 0), x=0, y=0, z=0.0),
     M.MAV_MISSION_INVALID_PARAM1),                                                          # PX4 would wrap it
])
def test_invalid_item_ends_the_upload_with_its_error_and_keeps_the_mission(bad, error):
    changes = []
    store = missions.MissionStore(lambda t, items: changes.append(len(items)))
    assert _upload(store, [_item(0)]).type == M.MAV_MISSION_ACCEPTED
    reply = _upload(store, [_item(0), bad, _item(2)])
    assert (reply.get_type(), reply.type) == ("MISSION_ACK", error)
    assert len(store.lists[M.MAV_MISSION_TYPE_MISSION]) == 1 and changes == [1]         # the old one is in use
    (req,) = store.handle(_from_gcs(M.MAVLink_mission_request_int_message(1, 1, 0, 0)))
    assert req.get_type() == "MISSION_ITEM_INT"                                       # and can be sent back


def test_items_px4_takes_are_stored_nan_as_unset():
    """What MAVSDK and QGroundControl upload: waypoints with NaN yaw, a takeoff with NaN params, DO_CHANGE_SPEED
    with a NaN altitude, a land item, a return item; the float form's DO item with NaN x."""
    store = missions.MissionStore()
    items = [_item(0, command=M.MAV_CMD_NAV_TAKEOFF, params=(NAN, NAN, NAN, NAN)), _item(1, params=(0.5, 1, 0, NAN)),
             _item(2, frame=M.MAV_FRAME_MISSION, command=M.MAV_CMD_DO_CHANGE_SPEED, params=(1, 5, -1, 0), x=0, y=0,
                   z=NAN),
             _item(3, frame=M.MAV_FRAME_GLOBAL_INT, z=493.0), _item(4, command=M.MAV_CMD_NAV_LAND, z=0.0),
             _item(5, frame=M.MAV_FRAME_MISSION, command=M.MAV_CMD_NAV_RETURN_TO_LAUNCH, x=NAN, y=NAN, z=NAN,
                   as_int=False)]
    assert _upload(store, items).type == M.MAV_MISSION_ACCEPTED
    stored = store.lists[M.MAV_MISSION_TYPE_MISSION]
    assert [it.command for it in stored] == [22, 16, 178, 16, 21, 20] and (stored[5].x, stored[5].y) == (0, 0)


# --- a real plant, pymavlink as the ground station ---------------------------------------------------------------
@pytest.fixture
def gcs(tmp_path):
    with PlantProcess(tmp_path, "--lockstep", gcs=True) as plant:
        c = plant.client(port=plant.gcs_remote_port, sysid=255)
        yield c
        c.close()


def _mission(c, types, predicate=lambda m: True, timeout=3.0):
    return wait_for(c, predicate, types, timeout)


def test_mission_protocol_over_udp(gcs):
    for t in TYPES:
        gcs.mav.mission_request_list_send(1, 1, t)
        count = _mission(gcs, "MISSION_COUNT", lambda m, t=t: m.mission_type == t)
        assert count is not None and count.count == 0, f"no MISSION_COUNT 0 for mission type {t}"
    gcs.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    ack = _mission(gcs, "MISSION_ACK")
    assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED

    plan = [_waypoint(0, 473_977_000, 5.0), _waypoint(1, 473_978_000, 6.0), _waypoint(2, 473_979_000, 7.0)]
    gcs.mav.mission_count_send(1, 1, len(plan), M.MAV_MISSION_TYPE_MISSION)
    for _ in plan:
        req = _mission(gcs, "MISSION_REQUEST_INT")
        assert req is not None, "the plant did not request the next item"
        gcs.mav.send(plan[req.seq])
    ack = _mission(gcs, "MISSION_ACK")
    assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED

    gcs.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    count = _mission(gcs, "MISSION_COUNT")
    assert count is not None and count.count == 3
    for k in range(3):
        gcs.mav.mission_request_int_send(1, 1, k, M.MAV_MISSION_TYPE_MISSION)
        item = _mission(gcs, "MISSION_ITEM_INT", lambda m, k=k: m.seq == k)
        assert item is not None and (item.x, item.z) == (plan[k].x, plan[k].z)

    # MISSION_SET_CURRENT: answered with MISSION_CURRENT; outside the mission MISSION_ACK(INVALID_SEQUENCE)
    gcs.mav.mission_set_current_send(1, 1, 2)
    current = _mission(gcs, "MISSION_CURRENT", lambda m: m.seq == 2)
    assert current is not None and (current.total, current.mission_state) == (3, M.MISSION_STATE_NOT_STARTED)
    gcs.mav.mission_set_current_send(1, 1, 3)
    bad = _mission(gcs, "MISSION_ACK")
    assert bad is not None and bad.type == M.MAV_MISSION_INVALID_SEQUENCE
    # MISSION_START (PX4's commander): Mission mode and armed at once, the mission ACTIVE from param1
    assert command(gcs, M.MAV_CMD_MISSION_START, 1) == M.MAV_RESULT_ACCEPTED
    hb = _mission(gcs, "HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.custom_mode == (4 << 16) | (4 << 24)      # AUTO.MISSION
    current = _mission(gcs, "MISSION_CURRENT", lambda m: m.mission_state == M.MISSION_STATE_ACTIVE)
    assert current is not None and (current.seq, current.total, current.mission_mode) == (1, 3, 1)


def test_capabilities_are_what_the_plant_does(gcs):
    """AUTOPILOT_VERSION as PX4 SITL announces it (Mavlink::send_autopilot_capabilities) but FLIGHT_TERMINATION,
    which the plant does not do; MISSION_INT is what makes MAVSDK use the mission protocol."""
    assert command(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    version = _mission(gcs, "AUTOPILOT_VERSION")
    assert version is not None
    expected = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_FTP
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | 1024 | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
    assert version.capabilities == expected
    assert not version.capabilities & M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    assert command(gcs, M.MAV_CMD_DO_FLIGHTTERMINATION, 1) == M.MAV_RESULT_UNSUPPORTED


def test_param_set_refused_at_once_with_param_error_value_and_text(gcs):
    """A refused PARAM_SET: PARAM_ERROR (MAVSDK 4 reports it and stops retrying), then the unchanged PARAM_VALUE
    (PX4's answer, what older clients read) and the reason as STATUSTEXT; a good one is echoed."""
    gcs.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 100.0, M.MAV_PARAM_TYPE_REAL32)
    error = _mission(gcs, "PARAM_ERROR")
    value = _mission(gcs, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE")
    text = _mission(gcs, "STATUSTEXT", lambda m: "MPC_XY_CRUISE" in m.text)
    assert error is not None and (error.param_id, error.error) == ("MPC_XY_CRUISE", M.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
    assert value is not None and value.param_value == 5.0
    assert text is not None and "must be in [3, 20] m/s" in text.text
    gcs.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    error = _mission(gcs, "PARAM_ERROR")
    assert error is not None and error.error == M.MAV_PARAM_ERROR_DOES_NOT_EXIST
    gcs.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 8.0, M.MAV_PARAM_TYPE_REAL32)
    value = _mission(gcs, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE")
    assert value is not None and value.param_value == 8.0


def test_ftp_nak_and_chunked_statustext_over_udp(gcs):
    payload = FTP_HEADER.pack(0, 0, 4, 18, 0, 0, 0) + b"@PARAM/param.pck\0"
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(payload.ljust(251, b"\0")))
    reply = _mission(gcs, "FILE_TRANSFER_PROTOCOL")
    assert reply is not None
    body = bytes(reply.payload)
    assert (body[3], body[5], body[12]) == (129, 4, 10)           # NAK of OpenFileRO: FileNotFound

    gcs.mav.param_set_send(1, 1, b"COM_DISARM_PRFLT", 99.0, M.MAV_PARAM_TYPE_REAL32)
    chunks = []
    while (m := _mission(gcs, "STATUSTEXT", lambda m: m.id != 0)) is not None:
        chunks.append(m)
        if len(m.text) < 50:
            break
    assert len(chunks) >= 2 and [m.chunk_seq for m in chunks] == list(range(len(chunks)))
    text = "".join(m.text for m in chunks)
    assert text.startswith("param COM_DISARM_PRFLT: must be in [-1, 20] s, got 99")
