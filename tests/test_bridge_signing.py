"""MAVLink 2 signing: key files, signed links, every refusal counted, and pymavlink's mavutil as independent peer."""
import asyncio
import os

import pytest

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.link import FrameRejected, Link
from mavlink_bridge.transport import Partner
from mavlink_bridge.signing import (NEW_STREAM_MAX_LAG, Signer, SigningKeyError, load_key, now_timestamp,
                                    write_key)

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


def test_a_new_stream_more_than_a_minute_old_is_refused():
    rx = Link(245, 190, signer=Signer(KEY))
    old = Link(1, 1, signer=Signer(KEY, timestamp=rx.signer.timestamp - NEW_STREAM_MAX_LAG - 1000))
    assert rx.receive_datagram(old.encode(mm.heartbeat())) == [FrameRejected("stale_streams", 0, 1, 1)]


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
