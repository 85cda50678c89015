"""Link codec: round trips, interoperability with plain pymavlink, fuzzing, sequence loss and duplicates."""
import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import SPECS, EncodeError, mavlink as M
from mavlink_bridge.link import MAX_DATAGRAM_LEN, Link, MessagesLost

# Every message the plant or the app sends or receives.
PROJECT_MESSAGES = [
    "HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "STATUSTEXT", "HIGHRES_IMU", "ODOMETRY", "ATTITUDE",
    "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "ALTITUDE",
    "TIMESYNC", "AUTOPILOT_VERSION", "PARAM_VALUE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
    "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
    "ACTUATOR_CONTROL_TARGET", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "RADIO_STATUS", "SET_MODE",
    "COMMAND_INT", "HIL_ACTUATOR_CONTROLS", "GLOBAL_POSITION_INT", "BATTERY_STATUS", "SYSTEM_TIME", "PING",
    "MESSAGE_INTERVAL",
]
CLASSES = [M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")] for name in PROJECT_MESSAGES]

_INTS = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
         "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
         "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}


def _field_strategy(cls, name, typ):
    """Values that survive the wire exactly: float32 floats (NaN included), in-range ints, NUL-free strings."""
    wire = cls.ordered_fieldnames.index(name)
    n = cls.array_lengths[wire]
    if typ == "char":
        return st.binary(min_size=0, max_size=n or 1).map(lambda b: b.replace(b"\0", b"x"))
    if typ in ("float", "double"):
        base = st.floats(width=32 if typ == "float" else 64, allow_infinity=True, allow_nan=True)
    else:
        base = st.integers(*_INTS[typ])
    return st.lists(base, min_size=n, max_size=n) if n else base


def message_strategy(cls):
    fields = [_field_strategy(cls, name, typ) for name, typ in zip(cls.fieldnames, cls.fieldtypes)]
    return st.tuples(*fields).map(lambda args: cls(*args))


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same(a, b):
    """Equal as the wire carries them: floats compared as float32, NaN equal to NaN."""
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return isinstance(b, float) and (math.isnan(a) and math.isnan(b) or f32(a) == b)
    return a == b


def assert_same_fields(sent, got):
    assert type(got) is type(sent)
    for name in sent.get_fieldnames():
        assert same(getattr(sent, name), getattr(got, name)), (name, getattr(sent, name), getattr(got, name))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.msgname)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_encode_decode_round_trip(cls, data):
    msg = data.draw(message_strategy(cls))
    tx, rx = Link(1, 1), Link(245, 190)
    frame = tx.encode(msg)
    (got,) = rx.receive_datagram(frame)
    assert_same_fields(msg, got)
    assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (1, 1, 0)
    assert got.get_msgbuf() == frame and rx.stats.errors == 0


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.msgname)
@settings(max_examples=15, deadline=None)
@given(data=st.data())
def test_plain_pymavlink_reads_our_frames_and_we_read_its(cls, data):
    msg = data.draw(message_strategy(cls))
    theirs = M.MAVLink(None, srcSystem=7, srcComponent=3)
    ours = Link(7, 3)
    their_frame = msg.pack(theirs)
    our_frame = ours.encode(msg)
    assert our_frame == their_frame                  # same ids, seq 0, no signing: byte for byte
    assert_same_fields(msg, theirs.decode(bytearray(our_frame)))
    (got,) = Link(1, 1).receive_datagram(their_frame)
    assert_same_fields(msg, got)


def test_floats_come_back_as_float32():
    msg = mm.local_position_ned(time_boot_ms=5, position_ned=(0.1, 1e-40, 3.4e38), velocity_ned=(1 / 3, -2.5, 7))
    (got,) = Link(2, 1).receive_datagram(Link(1, 1).encode(msg))
    for name in ("x", "y", "z", "vx", "vy", "vz"):
        assert getattr(got, name) == f32(getattr(msg, name))


def test_typed_constructors_fill_what_pymavlink_needs():
    link, rx = Link(1, 1), Link(245, 190)
    built = [
        mm.heartbeat(), mm.statustext("Takeoff detected " * 5), mm.command_long(400, [1], target_system=1,
                                                                                target_component=1),
        mm.command_ack(400, M.MAV_RESULT_ACCEPTED, target_system=245, target_component=190),
        mm.param_value("MPC_THR_HOVER", 0.5, param_count=1, param_index=0),
        mm.param_request_read("MPC_THR_HOVER", target_system=1, target_component=1),
        mm.param_set("COM_OF_LOSS_T", 1.0, target_system=1, target_component=1),
        mm.param_request_list(target_system=1, target_component=1),
        mm.highres_imu(time_usec=1, acc_frd=(0, 0, -9.81), gyro_frd=(0.1, 0, 0)),
        mm.odometry(time_usec=2, position_ned=(1, 2, -3), q_ned_frd=(1, 0, 0, 0), velocity_ned=(0, 0, 0),
                    rates_frd=(0, 0, 0)),
        mm.attitude(time_boot_ms=3, roll=0.1, pitch=0.2, yaw=0.3, rates_frd=(0, 0, 0)),
        mm.attitude_quaternion(time_boot_ms=3, q_ned_frd=(1, 0, 0, 0), rates_frd=(0, 0, 0)),
        mm.sys_status(), mm.extended_sys_state(landed_state=M.MAV_LANDED_STATE_ON_GROUND),
        mm.home_position(latitude_e7=473977420, longitude_e7=85455940, altitude_mm=488000, position_ned=(0, 0, 0)),
        mm.altitude(time_usec=4, monotonic_m=1, amsl_m=489, local_m=1, relative_m=1),
        mm.timesync(tc1_ns=0, ts1_ns=123), mm.autopilot_version(flight_sw_version=0x010F00FF),
        mm.set_attitude_target(target_system=1, target_component=1, thrust=0.6, rates_frd=(0.1, -0.2, 0.3)),
        mm.set_position_target_local_ned(target_system=1, target_component=1, type_mask=mm.POSITION_MASK_POSITION,
                                         position_ned=(0, 0, -2), yaw=0.0),
        mm.set_actuator_control_target(target_system=1, target_component=1, controls=[0.5] * 4 + [0] * 4),
        mm.actuator_control_target(time_usec=5, controls=[0.1] * 8),
        mm.attitude_target(time_boot_ms=6, type_mask=128, q_ned_frd=(1, 0, 0, 0), rates_frd=(0, 0, 0), thrust=0.5),
        mm.position_target_local_ned(time_boot_ms=7, type_mask=mm.POSITION_MASK_VELOCITY, velocity_ned=(1, 0, 0)),
        mm.radio_status(), mm.set_mode(target_system=1, base_mode=1, custom_mode=6 << 16),
    ]
    got = rx.receive_datagram(b"".join(link.encode(m) for m in built))
    assert len(got) == len(built) and rx.stats.errors == 0 and rx.stats.lost == 0
    for sent, back in zip(built, got):
        assert_same_fields(sent, back)
    assert got[1].text == "Takeoff detected " * 2 + "Takeoff detected"[:16]      # cut to 50 bytes
    assert got[2].param1 == 1.0 and got[2].param7 == 0.0
    assert got[4].param_id == "MPC_THR_HOVER"


def test_bad_messages_raise_encode_error_and_leave_the_link_as_it_was():
    link = Link(1, 1)
    bad = [
        M.MAVLink_heartbeat_message(300, 0, 0, 0, 0, 3),                            # uint8 out of range
        mm.attitude(time_boot_ms=0, roll=1e39, pitch=0, yaw=0, rates_frd=(0, 0, 0)),   # beyond float32
        M.MAVLink_command_long_message(1, 1, "400", 0, 1, 0, 0, 0, 0, 0, 0),        # str for uint16
        M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0], 0, 0, 0, 0.5),   # q with 3 elements
        object(),
    ]
    for msg in bad:
        with pytest.raises(EncodeError):
            link.encode(msg)
    assert link.stats.messages_sent == 0
    (got,) = Link(2, 1).receive_datagram(link.encode(mm.heartbeat()))
    assert got.get_seq() == 0                                                     # no sequence number was used


def test_every_dialect_message_has_a_spec():
    # plus PROTOCOL_VERSION (300), which no pymavlink dialect has: mavlink_bridge.messages registers it
    assert set(SPECS) == set(M.mavlink_map) | {mm.MAVLINK_MSG_ID_PROTOCOL_VERSION}


# --- fuzzing -----------------------------------------------------------------------------------------------------
def _valid_frames():
    link = Link(1, 1)
    msgs = [mm.heartbeat(), mm.highres_imu(time_usec=1, acc_frd=(0, 0, -9.8), gyro_frd=(0, 0, 0)),
            mm.set_attitude_target(target_system=1, target_component=1, thrust=0.5),
            mm.statustext("fuzz"), mm.command_long(400, [1], target_system=1, target_component=1)]
    return [link.encode(m) for m in msgs]


def _unknown_id_frame(msgid=0xABCDEF):
    body = struct.pack("<BBBBBBBHB", 0xFD, 4, 0, 0, 0, 1, 1, msgid & 0xFFFF, msgid >> 16) + b"\x01\x02\x03\x04"
    return body + b"\x00\x00"


def test_100k_fuzzed_datagrams_never_raise_and_are_all_counted():
    rng = random.Random(20261214)
    frames = _valid_frames()
    link = Link(245, 190)
    expected = dict(truncated=0, crc_failures=0, unknown_ids=0, oversized=0)
    for k in range(100_000):
        kind = k % 6
        frame = frames[rng.randrange(len(frames))]
        if kind == 0:                                           # random bytes
            data = rng.randbytes(rng.randrange(1, 300))
        elif kind == 1:                                         # a valid frame cut short
            data = frame[:rng.randrange(1, len(frame))]
            expected["truncated"] += 1
        elif kind == 2:                                         # one bit flipped in payload or CRC
            pos = rng.randrange(10, len(frame))
            data = frame[:pos] + bytes((frame[pos] ^ (1 << rng.randrange(8)),)) + frame[pos + 1:]
            expected["crc_failures"] += 1
        elif kind == 3:
            data = _unknown_id_frame(rng.randrange(60000, 2**24))
            expected["unknown_ids"] += 1
        elif kind == 4:
            data = rng.randbytes(MAX_DATAGRAM_LEN + 1 + rng.randrange(100))
            expected["oversized"] += 1
        else:                                                   # random bytes anywhere in a valid frame
            pos = rng.randrange(len(frame))
            data = frame[:pos] + rng.randbytes(rng.randrange(1, 8)) + frame[pos + 1:]
        errors_before = link.stats.errors
        if not link.receive_datagram(data):
            assert link.stats.errors > errors_before, data.hex()
    stats = link.stats
    assert stats.datagrams_in == 100_000
    assert stats.truncated >= expected["truncated"]             # random bytes may be truncated frames too
    assert stats.crc_failures >= expected["crc_failures"]
    assert stats.unknown_ids >= expected["unknown_ids"]
    assert stats.oversized == expected["oversized"]
    # the link still works afterwards
    (hb,) = link.receive_datagram(Link(9, 9).encode(mm.heartbeat()))
    assert hb.get_srcSystem() == 9


@pytest.mark.parametrize("data, counter", [
    (b"\x00\x01\x02", "junk"),
    (b"\xfd\x05\x00", "truncated"),
    (b"\xfd\x01\x02\x00\x00\x01\x01\x00\x00\x00\x00\x00\x00", "bad_headers"),    # incompat flag 0x02
    (_unknown_id_frame(), "unknown_ids"),
    (b"\xfe\x01\x00\x01\x01\x00\x07\x00\x00", "mavlink1"),
    (b"\xfd" + b"\x00" * MAX_DATAGRAM_LEN, "oversized"),
])
def test_each_kind_of_garbage_has_its_counter(data, counter):
    link = Link(1, 1)
    assert link.receive_datagram(data) == []
    assert getattr(link.stats, counter) == 1


def test_frames_after_junk_in_one_datagram_are_still_found():
    frames = _valid_frames()
    link = Link(245, 190)
    got = link.receive_datagram(b"\x00\x11junk" + frames[0] + b"\x22" + frames[1])
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HIGHRES_IMU"]
    assert link.stats.junk == 2


def test_a_crc_failure_is_counted_once_and_the_next_frame_is_read():
    a, b = _valid_frames()[:2]
    broken = a[:-1] + bytes((a[-1] ^ 0xFF,))
    link = Link(245, 190)
    got = link.receive_datagram(broken + b)
    assert [m.get_type() for m in got] == ["HIGHRES_IMU"]
    assert link.stats.crc_failures == 1 and link.stats.errors == 1


# --- sequence numbers ----------------------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=700), st.integers(0, 255))
def test_sequence_gaps_are_counted_as_loss_exactly(keep, start_seq):
    keep[0] = keep[-1] = True           # the first frame opens the stream, the last reveals any trailing gap
    # a gap of 256 or more cannot be seen in an 8-bit sequence: keep at least one frame in every 255
    for i in range(0, len(keep), 255):
        keep[i] = True
    tx, rx = Link(1, 1), Link(245, 190)
    for _ in range(start_seq):
        tx.encode(mm.heartbeat())       # frames never delivered: the stream opens at seq start_seq
    events = []
    for k in keep:
        frame = tx.encode(mm.heartbeat())
        if k:
            events += rx.receive_datagram(frame)
    dropped = keep.count(False)
    assert rx.stats.lost == dropped == rx.stats.streams[(1, 1)].lost
    assert sum(e.count for e in events if isinstance(e, MessagesLost)) == dropped
    assert rx.stats.messages_received == keep.count(True)


def test_loss_is_tracked_per_stream():
    a, b, rx = Link(1, 1), Link(1, 2), Link(245, 190)
    for i in range(10):
        fa, fb = a.encode(mm.heartbeat()), b.encode(mm.heartbeat())
        if i != 3:
            rx.receive_datagram(fa)
        if i not in (5, 6):
            rx.receive_datagram(fb)
    assert rx.stats.streams[(1, 1)].lost == 1 and rx.stats.streams[(1, 2)].lost == 2
    assert rx.stats.lost == 3


def test_duplicate_frames_are_detected_and_dropped():
    tx, rx = Link(1, 1), Link(245, 190)
    first, second = tx.encode(mm.heartbeat()), tx.encode(mm.statustext("x"))
    assert len(rx.receive_datagram(first)) == 1
    assert rx.receive_datagram(first) == []
    assert len(rx.receive_datagram(second)) == 1
    assert rx.receive_datagram(second + second) == []
    assert rx.stats.duplicates == 3 and rx.stats.lost == 0 and rx.stats.messages_received == 2


def test_a_sender_that_never_advances_seq_is_not_loss():
    """pymavlink's msg.pack(mav) without mav.send() keeps seq fixed; different content is not a duplicate."""
    theirs = M.MAVLink(None, 1, 1)
    rx = Link(245, 190)
    got = rx.receive_datagram(mm.statustext("a").pack(theirs) + mm.statustext("b").pack(theirs))
    assert [m.text for m in got] == ["a", "b"]
    assert rx.stats.lost == 0 and rx.stats.duplicates == 0
