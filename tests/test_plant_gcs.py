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

    assert command(gcs, M.MAV_CMD_MISSION_START) == M.MAV_RESULT_DENIED
    text = _mission(gcs, "STATUSTEXT", lambda m: "Mission" in m.text)
    assert text is not None and "not supported" in text.text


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
