"""MAVLink 2 signing: key files, signed links, every refusal counted, and pymavlink's mavutil as independent peer."""
import asyncio
import os

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.link import FrameRejected, Link
from mavlink_bridge.transport import Partner
from mavlink_bridge.signing import (FRESHNESS_REALTIME_S, REPLAY_WINDOW, Signer, SigningKeyError, SigningStreams,
                                    load_key, now_timestamp, write_key)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def signed_pair(**receiver_kw):
    t = now_timestamp()
    return Link(1, 1, signer=Signer(KEY, link_id=3, timestamp=t)), Link(245, 190, signer=Signer(KEY, timestamp=t,
                                                                                                **receiver_kw))


# --- key files -----------------------------------------------------------------------------------------------------
def test_key_file_hex_and_raw(tmp_path):
    write_key(tmp_path / "hex.key", KEY)
    assert load_key(tmp_path / "hex.key") == KEY
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_key(raw) == KEY


def test_loose_key_file_permissions_are_refused_naming_file_and_mode(tmp_path):
    path = tmp_path / "loose.key"
    write_key(path, KEY)
    path.chmod(0o644)
    with pytest.raises(SigningKeyError, match=r"loose\.key: permissions 0644 are too open"):
        load_key(path)
    path.chmod(0o620)
    with pytest.raises(SigningKeyError, match="0620"):
        load_key(path)


@pytest.mark.parametrize("content, problem", [(b"short", "got 5 bytes"), (b"zz" * 32, "got 64 bytes")])
def test_bad_key_files(tmp_path, content, problem):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    path.chmod(0o600)
    with pytest.raises(SigningKeyError, match=problem):
        load_key(path)
    with pytest.raises(SigningKeyError, match="cannot read signing key"):
        load_key(tmp_path / "missing.key")


# --- signed links, our side only -----------------------------------------------------------------------------------
def test_signed_link_works_both_ways():
    a, b = signed_pair()
    (cmd,) = b.receive_datagram(a.encode(mm.command_long(400, [1], target_system=245, target_component=190)))
    assert cmd.get_signed() and cmd.get_link_id() == 3
    (ack,) = a.receive_datagram(b.encode(mm.command_ack(400, 0)))
    assert ack.get_signed()
    assert a.stats.errors == b.stats.errors == 0


def test_unsigned_frames_are_refused_except_the_allow_list():
    _, rx = signed_pair()
    plain = Link(1, 1)
    got = rx.receive_datagram(plain.encode(mm.command_long(400, [1], target_system=245, target_component=190)))
    assert got == [FrameRejected("unsigned_refused", M.MAVLINK_MSG_ID_COMMAND_LONG, 1, 1)]
    allowed = rx.receive_datagram(plain.encode(mm.heartbeat()) + plain.encode(mm.radio_status()))
    assert [m.get_type() for m in allowed] == ["HEARTBEAT", "RADIO_STATUS"]
    assert not any(m.get_signed() for m in allowed)
    refused = rx.receive_datagram(plain.encode(mm.statustext("x")) + plain.encode(
        mm.set_attitude_target(target_system=245, target_component=190, thrust=1.0)))
    assert all(isinstance(e, FrameRejected) for e in refused) and len(refused) == 2
    assert rx.stats.unsigned_refused == 3 and rx.stats.unsigned_accepted == 2


def test_forged_heartbeat_is_refused_although_heartbeat_may_come_unsigned():
    _, rx = signed_pair()
    forger = Link(1, 1, signer=Signer(OTHER_KEY))
    (event,) = rx.receive_datagram(forger.encode(mm.heartbeat()))
    assert event == FrameRejected("bad_signatures", M.MAVLINK_MSG_ID_HEARTBEAT, 1, 1)
    honest, _ = signed_pair()
    frame = bytearray(honest.encode(mm.radio_status()))
    frame[-1] ^= 0x01                                       # tamper with the signature itself
    assert isinstance(rx.receive_datagram(bytes(frame))[0], FrameRejected)
    assert rx.stats.bad_signatures == 2 and rx.stats.unsigned_accepted == 0 and rx.stats.messages_received == 0


def test_replayed_frames_are_refused_and_do_not_disturb_the_stream():
    tx, rx = signed_pair()
    first = tx.encode(mm.heartbeat())
    assert len(rx.receive_datagram(first)) == 1
    assert rx.receive_datagram(first) == [FrameRejected("replayed", 0, 1, 1)]
    assert len(rx.receive_datagram(tx.encode(mm.heartbeat()))) == 1
    assert rx.stats.replayed == 1 and rx.stats.lost == 0 and rx.stats.duplicates == 0


def test_a_forged_frame_cannot_push_a_stream_timestamp_forward():
    """pymavlink stores the timestamp before checking the signature; we check the signature first."""
    tx, rx = signed_pair()
    forger = Link(1, 1, signer=Signer(OTHER_KEY, link_id=3, timestamp=tx.signer.timestamp + 10**9))
    rx.receive_datagram(tx.encode(mm.heartbeat()))
    rx.receive_datagram(forger.encode(mm.heartbeat()))
    assert len(rx.receive_datagram(tx.encode(mm.heartbeat()))) == 1


def _past(seconds: float):
    """A signer clock that is `seconds` behind the wall clock (a frame signed then and replayed now)."""
    return lambda: now_timestamp() - int(seconds * 100_000)


def test_a_frame_more_than_a_minute_old_is_refused_on_new_and_known_streams():
    rx = Link(245, 190, signer=Signer(KEY))
    old = Link(1, 1, signer=Signer(KEY, clock=_past(120)))
    assert rx.receive_datagram(old.encode(mm.heartbeat())) == [FrameRejected("stale", 0, 1, 1)]
    fresh = Link(1, 1, signer=Signer(KEY))
    assert len(rx.receive_datagram(fresh.encode(mm.heartbeat()))) == 1      # now a known stream
    assert rx.receive_datagram(old.encode(mm.heartbeat())) == [FrameRejected("stale", 0, 1, 1)]
    edge = Link(1, 1, signer=Signer(KEY, clock=_past(REPLAY_WINDOW / 100_000 - 5), link_id=7))
    assert len(rx.receive_datagram(edge.encode(mm.heartbeat()))) == 1      # 55 s old: inside the window


def test_the_window_follows_the_wall_clock_not_a_counter():
    """Issue 17: the old check compared with the link's own counter, which moves one tick per frame sent."""
    now = [now_timestamp()]
    rx = Link(245, 190, signer=Signer(KEY, clock=lambda: now[0]))
    tx = Link(1, 1, signer=Signer(KEY, clock=lambda: now[0] - 30 * 100_000))     # a clock 30 s slow
    frame = tx.encode(mm.heartbeat())
    now[0] += 145 * 100_000                                 # 145 s later, nothing sent in between
    assert rx.receive_datagram(frame) == [FrameRejected("stale", 0, 1, 1)]


def test_a_frame_held_back_longer_than_the_freshness_window_is_late_and_moves_nothing():
    """Issue 28: a relay kept valid signatures and held setpoints back 0.4 s. Rule 5: older than the receiver's
    freshness window on its wall clock is `late`; a late frame does not move its stream, so the next fresh one is
    taken."""
    now = [now_timestamp()]
    rx = Link(245, 190, signer=Signer(KEY, clock=lambda: now[0], freshness_s=FRESHNESS_REALTIME_S))
    tx = Link(1, 1, signer=Signer(KEY, clock=lambda: now[0]))
    held = tx.encode(mm.heartbeat())
    now[0] += int(0.04 * 100_000)                                           # 40 ms under way: taken
    assert len(rx.receive_datagram(tx.encode(mm.heartbeat()))) == 1
    assert rx.receive_datagram(held) == [FrameRejected("replayed", 0, 1, 1)]     # older than the one just taken
    late = tx.encode(mm.heartbeat())
    now[0] += int(0.4 * 100_000)                                            # held back 0.4 s
    assert rx.receive_datagram(late) == [FrameRejected("late", 0, 1, 1)] and rx.stats.late == 1
    after = rx.receive_datagram(tx.encode(mm.heartbeat()))                  # the fresh one after it (the late
    assert [m.get_type() for m in after if hasattr(m, "get_type")] == ["HEARTBEAT"]   # one counts as lost)
    with pytest.raises(ValueError, match="freshness_s"):
        Signer(KEY, freshness_s=0.0)
    assert Signer(KEY).freshness_s is None                                   # lockstep: no wall-clock window


def test_outgoing_timestamps_follow_the_wall_clock_and_never_repeat():
    now = [now_timestamp()]
    signer = Signer(KEY, clock=lambda: now[0])
    tx = Link(1, 1, signer=signer)
    stamps = [int.from_bytes(tx.encode(mm.heartbeat())[-12:-6], "little") for _ in range(3)]
    assert stamps == [now[0] + 1, now[0] + 2, now[0] + 3]
    now[0] += 500_000
    assert int.from_bytes(tx.encode(mm.heartbeat())[-12:-6], "little") == now[0] + 1


def _two_links():
    """The plant's shape: two local links (link ids 0 and 1) sharing one replay table."""
    table = SigningStreams()
    return Link(1, 1, signer=Signer(KEY, link_id=0, streams=table)), Link(1, 1, signer=Signer(KEY, link_id=1,
                                                                                               streams=table))


def test_frames_sniffed_on_one_link_are_refused_on_the_other():
    offboard, gcs = _two_links()
    app = Link(245, 190, signer=Signer(KEY))
    frames = [app.encode(mm.set_attitude_target(target_system=1, target_component=1, thrust=0.5)) for _ in range(5)]
    for f in frames:
        assert len(offboard.receive_datagram(f)) == 1
    assert all(gcs.receive_datagram(f) == [FrameRejected("wrong_link", M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                                                         245, 190)] for f in frames)
    # also when the replay reaches the other link before the original reaches its own
    later = app.encode(mm.command_long(400, [0, 21196], target_system=1, target_component=1))
    assert gcs.receive_datagram(later) == [FrameRejected("wrong_link", M.MAVLINK_MSG_ID_COMMAND_LONG, 245, 190)]
    assert gcs.stats.wrong_link == 6 and gcs.stats.messages_received == 0


def test_a_stream_new_to_the_process_is_refused_on_the_other_link_once_claimed():
    offboard, gcs = _two_links()
    station = Link(255, 190, signer=Signer(KEY))
    frame = station.encode(mm.heartbeat())
    assert len(gcs.receive_datagram(frame)) == 1
    assert offboard.receive_datagram(station.encode(mm.heartbeat())) == [FrameRejected("wrong_link", 0, 255, 190)]
    assert gcs.receive_datagram(frame) == [FrameRejected("replayed", 0, 255, 190)]
    assert gcs.receive_datagram(station.encode(mm.heartbeat()))[-1].get_type() == "HEARTBEAT"


def test_a_heartbeat_from_another_link_of_the_sender_is_refused():
    """The plant signs its offboard link with link id 0 and its ground-station link with 1: a HEARTBEAT sniffed on
    the ground-station link and sent to the app under the plant's own ids is not the plant's offboard stream."""
    table = SigningStreams()
    plant_offboard = Link(1, 1, signer=Signer(KEY, link_id=0, streams=table))
    plant_gcs = Link(1, 1, signer=Signer(KEY, link_id=1, streams=table))
    app = Link(245, 190, signer=Signer(KEY))
    assert len(app.receive_datagram(plant_offboard.encode(mm.heartbeat()))) == 1
    assert app.receive_datagram(plant_gcs.encode(mm.heartbeat())) == [FrameRejected("wrong_link", 0, 1, 1)]
    assert len(app.receive_datagram(plant_offboard.encode(mm.heartbeat()))) == 1


def test_two_links_of_one_table_need_different_link_ids():
    table = SigningStreams()
    Signer(KEY, link_id=0, streams=table)
    with pytest.raises(ValueError, match="link id 0 is already used"):
        Signer(KEY, link_id=0, streams=table)


def test_a_wider_allow_list_is_honoured():
    _, rx = signed_pair(allow_unsigned=frozenset({M.MAVLINK_MSG_ID_STATUSTEXT}))
    assert rx.receive_datagram(Link(1, 1).encode(mm.statustext("ok")))[0].text == "ok"
    assert isinstance(rx.receive_datagram(Link(1, 1).encode(mm.heartbeat()))[0], FrameRejected)


# --- pymavlink mavutil as the independent peer, over loopback UDP ----------------------------------------------
def mavutil_peer(port, key, link_id=1):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                      dialect="common")
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None, link_id=link_id)
    return conn


def test_cross_check_with_mavutil_signing():
    async def main():
        # LAST: every peer below reaches the link (with PX4 latching only the first would)
        app = await MavConnection.open("udpin:127.0.0.1:0", sysid=245, compid=190, signer=Signer(KEY),
                                       partner=Partner.LAST)
        port = app.endpoint.local_address[1]
        good, forger, unsigned = mavutil_peer(port, KEY), mavutil_peer(port, OTHER_KEY, 2), mavutil_peer(port, None)
        try:
            good.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 1, 0, 3)
            (hb,) = await asyncio.wait_for(app.recv(), 5)
            assert hb.get_type() == "HEARTBEAT" and hb.get_signed()

            app.send(mm.command_long(400, [1], target_system=1, target_component=1))
            cmd = good.recv_match(type="COMMAND_LONG", blocking=True, timeout=5)
            assert cmd is not None and cmd._signed           # mavutil verified our signature (it allows no unsigned)

            forger.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 1, 0, 3)
            unsigned.mav.command_long_send(245, 190, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            unsigned.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 1, 0, 3)
            got = []
            for _ in range(3):
                got += await asyncio.wait_for(app.recv(), 5)
            assert got[:2] == [FrameRejected("bad_signatures", M.MAVLINK_MSG_ID_HEARTBEAT, 1, 1),
                               FrameRejected("unsigned_refused", M.MAVLINK_MSG_ID_COMMAND_LONG, 1, 1)]
            assert got[2].get_type() == "HEARTBEAT" and not got[2].get_signed()
            assert (app.link.stats.bad_signatures, app.link.stats.unsigned_refused) == (1, 1)
        finally:
            for peer in (good, forger, unsigned):
                peer.close()
            app.close()
    asyncio.run(asyncio.wait_for(main(), 30))


def test_mavutil_refuses_what_our_unsigned_link_sends():
    """The other direction of the cross-check: an unsigned frame from us is BAD_DATA to a signing mavutil."""
    async def main():
        app = await MavConnection.open("udpin:127.0.0.1:0", sysid=245, compid=190)        # no signer
        peer = mavutil_peer(app.endpoint.local_address[1], KEY)
        try:
            peer.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 1, 0, 3)
            await asyncio.wait_for(app.recv(), 5)
            app.send(mm.command_long(400, [1], target_system=1, target_component=1))
            bad = peer.recv_match(blocking=True, timeout=5)
            assert bad is not None and bad.get_type() == "BAD_DATA" and bad.reason == "Invalid signature"
        finally:
            peer.close()
            app.close()
    asyncio.run(asyncio.wait_for(main(), 30))
