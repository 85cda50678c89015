"""The streams a ground station shows (issue 18): BATTERY_STATUS, SYS_STATUS's battery and sensor bits, VFR_HUD,
GPS_RAW_INT, SERVO_OUTPUT_RAW, ACTUATOR_OUTPUT_STATUS and PROTOCOL_VERSION; first the builders on a snapshot,
then the plant as a real process on real UDP in lockstep, every datagram parsed by pymavlink's own codec (so the
messages of one datagram are known to come from one instant), PROTOCOL_VERSION by a hand parser."""
from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge import messages as mm
from mavlink_bridge.link import Link
from mavlink_bridge.signing import Signer
from sitl_plant import telemetry
from sitl_plant.battery import Battery
from sitl_plant.commander import Commander
from sitl_plant.config import Home
from sitl_plant.model import hover_state
from sitl_plant.params_protocol import ParamStore
from sitl_plant.vehicle.params import load_vehicle
from tests.plant_harness import PlantProcess

M = mavlink
OS4 = load_vehicle("os4")


def _snapshot(x, outputs=telemetry.MOTORS_OFF, armed=False, battery=None):
    c = Commander()
    c.armed = armed
    return telemetry.Snapshot(2.5, x, c, Home(), lambda: None, np.array([1.0, 0, 0, 0, 0.5]), lambda: 0, 0,
                              battery=battery, outputs=outputs) if battery is not None else \
        telemetry.Snapshot(2.5, x, c, Home(), lambda: None, np.array([1.0, 0, 0, 0, 0.5]), lambda: 0, 0,
                           outputs=outputs)


# --- builders ----------------------------------------------------------------------------------------------------
def test_gps_vfr_hud_and_global_position_agree():
    x = hover_state(OS4, position_enu=(30.0, 400.0, 12.0), velocity_enu=(3.0, 4.0, 1.5))[0]
    s = _snapshot(x, outputs=np.full(4, 0.75), armed=True)
    gps, gpi, hud = telemetry.gps_raw_int(s), telemetry.global_position_int(s), telemetry.vfr_hud(s)
    assert (gps.lat, gps.lon, gps.alt) == (gpi.lat, gpi.lon, gpi.alt)
    assert (gps.fix_type, gps.satellites_visible, gps.eph, gps.epv) == (M.GPS_FIX_TYPE_3D_FIX, 10, 70, 110)
    assert (gps.h_acc, gps.v_acc, gps.vel_acc) == (900, 1780, 400)
    assert gps.vel == 500 and gps.cog == round(math.degrees(math.atan2(3.0, 4.0)) * 100)   # NED: north 4, east 3
    assert hud.groundspeed == pytest.approx(5.0) and hud.airspeed == hud.groundspeed
    assert hud.climb == pytest.approx(1.5) and hud.alt == pytest.approx(Home().alt_amsl_m + 12.0)
    assert hud.heading == 90 and hud.throttle == 75                                       # nose East


def test_no_snapshot_can_change_the_default_outputs_of_another():
    x = hover_state(OS4)[0]
    first, second = (telemetry.Snapshot(2.5, x, Commander(), Home(), lambda: None, np.array([1.0, 0, 0, 0, 0.5]),
                                        lambda: 0, 0) for _ in range(2))
    with pytest.raises(ValueError, match="read-only"):
        first.outputs[0] = 1.0
    assert second.outputs.tolist() == [0.0] * 4
    assert telemetry.actuator_output_status(second).actuator[:4] == [0.0] * 4


def test_pwm_follows_the_outputs_and_idles_disarmed():
    x = hover_state(OS4)[0]
    outputs = np.array([0.0, 0.25, 0.5, 1.0])
    armed = telemetry.servo_output_raw(_snapshot(x, outputs, armed=True))
    assert [armed.servo1_raw, armed.servo2_raw, armed.servo3_raw, armed.servo4_raw] == [1000, 1250, 1500, 2000]
    assert armed.servo5_raw == 0 and armed.port == 0
    disarmed = telemetry.servo_output_raw(_snapshot(x, outputs, armed=False))
    assert [disarmed.servo1_raw, disarmed.servo2_raw, disarmed.servo3_raw, disarmed.servo4_raw] == [900] * 4
    status = telemetry.actuator_output_status(_snapshot(x, outputs, armed=True))
    assert status.active == 4 and status.actuator[:5] == [0.0, 0.25, 0.5, 1.0, 0.0]


def test_sys_status_reports_no_fence_as_px4_does_and_the_battery():
    bat = Battery(ParamStore().values, OS4)
    bat.update(0.004, np.full(4, OS4.hover_motor_speed_rad_s))
    b = bat.state()
    st = telemetry.sys_status(_snapshot(hover_state(OS4)[0], battery=b))
    fence = M.MAV_SYS_STATUS_GEOFENCE
    assert not st.onboard_control_sensors_present & fence and not st.onboard_control_sensors_enabled & fence
    assert st.onboard_control_sensors_health & fence                  # healthy: MAVProxy sees no breach
    for bit in (M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_SENSOR_BATTERY, M.MAV_SYS_STATUS_SENSOR_3D_GYRO):
        assert st.onboard_control_sensors_present & st.onboard_control_sensors_enabled & \
            st.onboard_control_sensors_health & bit
    assert st.voltage_battery == round(b.voltage_v * 1000) and st.current_battery == round(b.current_a * 100)
    assert st.battery_remaining == 100
    bs = telemetry.battery_status(_snapshot(hover_state(OS4)[0], battery=b))
    assert bs.voltages[0] == st.voltage_battery and bs.voltages[1:] == [65535] * 9
    assert (bs.current_battery, bs.current_consumed, bs.charge_state) == (st.current_battery, 0,
                                                                         M.MAV_BATTERY_CHARGE_STATE_OK)


def test_without_a_battery_the_fields_say_unknown():
    st = telemetry.sys_status(_snapshot(hover_state(OS4)[0]))
    assert (st.voltage_battery, st.current_battery, st.battery_remaining) == (65535, -1, -1)


# --- PROTOCOL_VERSION: an independent parser ----------------------------------------------------------------------
def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX, bit by bit (MAVLink's checksum), independent of fastcrc."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
    return crc


def _crc_extra_of_the_definition() -> int:
    """mavgen's CRC_EXTRA of PROTOCOL_VERSION's definition: name, then type and name of every field in wire
    order, the array length for arrays; the CRC's two bytes xored."""
    text = b"PROTOCOL_VERSION "
    crc = _x25(text)
    for typ, name, n in (("uint16_t", "version", 0), ("uint16_t", "min_version", 0), ("uint16_t", "max_version", 0),
                         ("uint8_t", "spec_version_hash", 8), ("uint8_t", "library_version_hash", 8)):
        crc = _x25(f"{typ} {name} ".encode(), crc)
        if n:
            crc = _x25(bytes([n]), crc)
    return (crc & 0xFF) ^ (crc >> 8)


def parse_protocol_version(data: bytes) -> list[dict]:
    """Every MAVLink 2 frame of message 300 in `data`, CRC checked with CRC_EXTRA 217."""
    out, i = [], 0
    while (i := data.find(b"\xfd", i)) >= 0 and i + 12 <= len(data):
        n, incompat = data[i + 1], data[i + 2]
        msgid = int.from_bytes(data[i + 7:i + 10], "little")
        end = i + 10 + n + 2 + (13 if incompat & 1 else 0)
        if msgid == 300:
            (crc,) = struct.unpack_from("<H", data, i + 10 + n)
            assert _x25(bytes([217]), _x25(data[i + 1:i + 10 + n])) == crc, "bad CRC"
            payload = data[i + 10:i + 10 + n].ljust(22, b"\0")
            version, lo, hi = struct.unpack_from("<HHH", payload)
            out.append({"version": version, "min": lo, "max": hi, "spec": payload[6:14], "lib": payload[14:22],
                        "signed": bool(incompat & 1), "sysid": data[i + 5], "compid": data[i + 6]})
        i = end
    return out


def test_protocol_version_frame_by_hand():
    assert _crc_extra_of_the_definition() == mm.PROTOCOL_VERSION_CRC_EXTRA == 217
    for signer in (None, Signer(bytes(range(32)))):
        (pv,) = parse_protocol_version(Link(1, 1, signer=signer).encode(mm.protocol_version()))
        assert (pv["version"], pv["min"], pv["max"], pv["signed"]) == (200, 100, 200, signer is not None)
        assert pv["spec"] == bytes(8) and (pv["sysid"], pv["compid"]) == (1, 1)
    # and our own link parses it back
    (back,) = Link(2, 1).receive_datagram(Link(1, 1).encode(mm.protocol_version()))
    assert (back.get_type(), back.version, back.max_version) == ("PROTOCOL_VERSION", 200, 200)


# --- the plant as a process ----------------------------------------------------------------------------------------
class RawClient:
    """A UDP socket on the plant's remote port; sends with pymavlink's encoder, parses every datagram with
    pymavlink's parser, one list of messages per datagram."""

    def __init__(self, plant: PlantProcess) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", plant.remote_port))
        self.sock.settimeout(5.0)
        self.plant = ("127.0.0.1", plant.port)
        self.tx = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        self.raw: list[bytes] = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.tx), self.plant)

    def datagram(self) -> list:
        data, _ = self.sock.recvfrom(65536)
        self.raw.append(data)
        return [m for m in (self.rx.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]

    def command(self, cmd: int, *params: float, tries: int = 50):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        for _ in range(tries):
            for m in self.datagram():
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return None

    def close(self) -> None:
        self.sock.close()


STREAMS = (M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_GPS_RAW_INT,
           M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
           M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_SYS_STATUS)


def _fly(c: RawClient, steps: int) -> list[dict]:
    """`steps` lockstep setpoints (their content is not flown: Takeoff / Hold fly the vehicle); the messages of
    each answer by type."""
    out = []
    for k in range(steps):
        c.send(M.MAVLink_set_attitude_target_message(k, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.5))
        while True:
            msgs = c.datagram()
            if any(m.get_type() == "ODOMETRY" for m in msgs):      # the step's datagram ends with ODOMETRY
                out.append({m.get_type(): m for m in msgs})
                break
    return out


def test_streams_from_a_real_plant_are_physically_sensible(tmp_path):
    with PlantProcess(tmp_path, "--lockstep") as plant:
        c = RawClient(plant)
        try:
            _check_flight(c)
        finally:
            c.close()
    rc, stats, err = plant.result
    assert rc == 0 and stats["server"]["handler_errors"] == 0, err


def _check_flight(c: RawClient) -> None:
    assert c.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 300) == M.MAV_RESULT_ACCEPTED
    # a small pack, so that a short flight uses a visible share of it (PARAM_SET applies at once)
    c.send(M.MAVLink_param_set_message(1, 1, b"BAT1_CAPACITY", 100.0, M.MAV_PARAM_TYPE_REAL32))
    for msgid in STREAMS:
        assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 20_000) == M.MAV_RESULT_ACCEPTED
    # ACK first, then PROTOCOL_VERSION in the next datagram (read by the next command's wait), hand-parsed
    acks = [k for k, d in enumerate(c.raw) if b"\xfd" in d and any(
        m.get_type() == "COMMAND_ACK" and m.command in (519, 512) for m in M.MAVLink(None).parse_buffer(d) or [])]
    versions = [(k, pv) for k, d in enumerate(c.raw) for pv in parse_protocol_version(d)]
    assert [(pv["version"], pv["min"], pv["max"]) for _, pv in versions] == [(200, 100, 200)] * 2
    assert [k for k, _ in versions] == [k + 1 for k in acks]
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW) == M.MAV_RESULT_ACCEPTED
    idle = next(m for m in c.datagram() if m.get_type() == "SERVO_OUTPUT_RAW")
    assert [idle.servo1_raw, idle.servo2_raw, idle.servo3_raw, idle.servo4_raw] == [900] * 4     # disarmed

    steps = _fly(c, 2)                                              # time starts: the streams' first sends
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == M.MAV_RESULT_ACCEPTED
    steps = _fly(c, 4000)                                           # 16 s: climb to 2.5 m, then hover
    full = [s for s in steps if all(t in s for t in ("BATTERY_STATUS", "VFR_HUD", "GPS_RAW_INT", "SYS_STATUS",
                                                      "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS",
                                                      "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"))]
    assert len(full) > 700, f"only {len(full)} steps with every stream"
    for s in full:                                                   # one datagram: one instant
        gps, gpi, hud, lpn = s["GPS_RAW_INT"], s["GLOBAL_POSITION_INT"], s["VFR_HUD"], s["LOCAL_POSITION_NED"]
        assert (gps.lat, gps.lon, gps.alt) == (gpi.lat, gpi.lon, gpi.alt) and gps.fix_type == 3
        assert hud.climb == -lpn.vz and hud.alt == pytest.approx(488.0 - lpn.z, abs=1e-3)
        pwm = [s["SERVO_OUTPUT_RAW"].servo1_raw, s["SERVO_OUTPUT_RAW"].servo2_raw,
               s["SERVO_OUTPUT_RAW"].servo3_raw, s["SERVO_OUTPUT_RAW"].servo4_raw]
        outs = s["ACTUATOR_OUTPUT_STATUS"].actuator[:4]
        assert all(abs(p - (1000 + 1000 * o)) <= 1 for p, o in zip(pwm, outs))
        bs, st = s["BATTERY_STATUS"], s["SYS_STATUS"]
        assert (bs.voltages[0], bs.current_battery) == (st.voltage_battery, st.current_battery)
    t = np.array([s["ACTUATOR_OUTPUT_STATUS"].time_usec * 1e-6 for s in full])
    v = np.array([s["BATTERY_STATUS"].voltages[0] * 1e-3 for s in full])
    i = np.array([s["BATTERY_STATUS"].current_battery * 1e-2 for s in full])
    used = np.array([s["BATTERY_STATUS"].current_consumed for s in full], dtype=float)
    z_up = np.array([-s["LOCAL_POSITION_NED"].z for s in full])
    pwm_mean = np.array([np.mean(s["ACTUATOR_OUTPUT_STATUS"].actuator[:4]) for s in full])
    assert z_up[-1] == pytest.approx(2.5, abs=0.2)                   # took off and hovers at MIS_TAKEOFF_ALT
    hover = t > t[-1] - 5.0
    # hover: motors at the hover output sqrt(m g / 4 K_T) / u_max, the voltage falls as the charge goes
    assert np.mean(pwm_mean[hover]) == pytest.approx(OS4.hover_motor_speed_rad_s / 300.0, abs=0.03)
    assert v[hover][-1] < v[hover][0] - 0.05
    # charge used grows by the integral of the current (current_consumed is whole mAh)
    charge_mah = np.concatenate([[0.0], np.cumsum(i[:-1] * np.diff(t))]) / 3.6
    assert used[-1] - used[0] == pytest.approx(charge_mah[-1], abs=1.5) and charge_mah[-1] > 5.0
    # sag: the open-circuit voltage v + i R never rises, the terminal voltage dips where the current jumps
    ocv = v + i * 0.05
    assert np.all(np.diff(ocv) <= 0.0025)                            # mV / cA rounding
    k = int(np.argmax(np.diff(i)))
    assert i[k + 1] - i[k] > 0.2 and v[k + 1] - v[k] == pytest.approx(-(i[k + 1] - i[k]) * 0.05, abs=0.003)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1) == M.MAV_RESULT_ACCEPTED
