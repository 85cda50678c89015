"""The ULog writer against PX4's format spec (version 1), read back with pyulog, PX4's own parser."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from pyulog import ULog

from offboard.logs.ulog.writer import MAGIC, Topic, ULogWriter

ATT = Topic("vehicle_attitude", (("uint64_t", "timestamp", 0), ("float", "q", 4), ("uint8_t", "quat_reset_counter", 0)))
ST = Topic("vehicle_status", (("uint64_t", "timestamp", 0), ("uint8_t", "nav_state", 0), ("bool", "failsafe", 0)))


def _log(tmp_path):
    w = ULogWriter(start_us=1000)
    w.info("sys_name", "mrise-offboard")
    w.info("time_ref_utc", 0)
    w.parameter("MPC_XY_P", 0.95)
    w.parameter("COM_DISARM_LAND", 2)
    att = np.zeros(4, ATT.dtype)
    att["timestamp"] = [1000, 2000, 3000, 4000]
    att["q"] = [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5], [0, 1, 0, 0], [0, 0, 0, 1]]
    att["quat_reset_counter"] = [0, 0, 1, 1]
    st = np.zeros(2, ST.dtype)
    st["timestamp"], st["nav_state"], st["failsafe"] = [1500, 3500], [4, 14], [0, 1]
    w.data(ATT, att)
    w.data(ST, st)
    w.log(2500, "Takeoff detected", "INFO")
    w.log(3600, "low battery", "WARN")
    return w, w.write(tmp_path / "t.ulg"), att


def test_pyulog_reads_back_every_part(tmp_path):
    _, path, att = _log(tmp_path)
    u = ULog(str(path))
    assert not u.file_corruption and u.start_timestamp == 1000
    assert u.msg_info_dict == {"sys_name": "mrise-offboard", "time_ref_utc": 0}
    assert u.initial_parameters == {"MPC_XY_P": pytest.approx(0.95), "COM_DISARM_LAND": 2}
    d = u.get_dataset("vehicle_attitude").data
    np.testing.assert_array_equal(d["timestamp"], att["timestamp"])
    np.testing.assert_array_equal(np.column_stack([d[f"q[{i}]"] for i in range(4)]), att["q"])
    np.testing.assert_array_equal(d["quat_reset_counter"], [0, 0, 1, 1])
    s = u.get_dataset("vehicle_status").data
    assert list(s["nav_state"]) == [4, 14] and list(s["failsafe"]) == [0, 1]
    assert [(m.timestamp, m.log_level_str(), m.message) for m in u.logged_messages] == [
        (2500, "INFO", "Takeoff detected"), (3600, "WARNING", "low battery")]


def test_the_bytes_follow_the_spec(tmp_path):
    w, path, _ = _log(tmp_path)
    data = path.read_bytes()
    assert data[:7] == MAGIC and data[7] == 1 and struct.unpack_from("<Q", data, 8)[0] == 1000
    size, kind = struct.unpack_from("<HB", data, 16)
    assert (size, chr(kind)) == (40, "B")                      # flag bits right after the header
    assert data[19:35] == bytes(16)                            # no compat / incompat flags
    # walk the messages: every one framed, the definitions before the first subscription, data in time order
    offset, kinds, stamps = 16, [], []
    while offset < len(data):
        size, kind = struct.unpack_from("<HB", data, offset)
        payload = data[offset + 3:offset + 3 + size]
        assert len(payload) == size
        kinds.append(chr(kind))
        if chr(kind) == "D":
            stamps.append(struct.unpack_from("<Q", payload, 2)[0])
        elif chr(kind) == "L":
            stamps.append(struct.unpack_from("<Q", payload, 1)[0])
        elif chr(kind) == "F":
            assert payload.decode().startswith(("vehicle_attitude:uint64_t timestamp;float[4] q;",
                                                "vehicle_status:uint64_t timestamp;uint8_t nav_state;"))
        offset += 3 + size
    assert offset == len(data)
    assert kinds[:kinds.index("A")] == ["B", "I", "I", "F", "F", "P", "P"]
    assert stamps == sorted(stamps) and len(stamps) == 8
    # a data message: msg_id (uint16) then the packed fields, no padding: 8 + 16 + 1 bytes
    assert ATT.dtype.itemsize == 25


def test_timestamps_that_go_backwards_are_refused():
    rows = np.zeros(2, ATT.dtype)
    rows["timestamp"] = [2000, 1000]
    with pytest.raises(ValueError, match="vehicle_attitude: timestamps go backwards"):
        ULogWriter().data(ATT, rows)


def test_a_topic_must_start_with_its_timestamp():
    with pytest.raises(ValueError, match="first field must be uint64_t timestamp"):
        Topic("bad", (("float", "x", 0),))


def test_the_file_appears_whole_or_not_at_all(tmp_path):
    w, path, _ = _log(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.ulg"]   # no .tmp left behind
    assert path.read_bytes() == w.to_bytes()
