"""The runner's view of the vehicle: a ground station that only listens on the plant's ground-station link.

The plant (as PX4 SITL) sends its GCS link to 127.0.0.1:<gcs remote port> from the start; this binds that port
and follows HEARTBEAT (armed, mode, MAV_STATE), EXTENDED_SYS_STATE (landed state), LOCAL_POSITION_NED
(altitude, plant time) and STATUSTEXT. So whether the vehicle failed over, landed and disarmed is judged from
what the vehicle itself reports, independently of the app (which may have been silenced by a fault, or may
have exited). The link is the plant's clean one: the offboard link's impairments do not apply to it.
"""
from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

from mavlink_bridge import EndpointClosed, MavConnection, Partner, decode_heartbeat, mavlink
from mavlink_bridge.px4 import CLIENT_COMPID, PX4_COMPID, PX4_SYSID

ON_GROUND_ALTITUDE_M = 0.3     # below this height above the start a disarmed vehicle counts as on the ground
FAILSAFE_TEXT = "Failsafe"     # the commander's STATUSTEXT prefix (sitl_plant.commander, as PX4's)
GCS_SYSID = 255                # QGroundControl's ids (px4-mavlink.md section 1); this station never sends
MAX_TEXTS = 200


@dataclass
class VehicleWatch:
    """What the vehicle reported, accumulated."""

    armed: bool = False
    ever_armed: bool = False
    mode: str | None = None
    system_status: int = mavlink.MAV_STATE_UNINIT
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    altitude_m: float = math.nan          # -z NED of LOCAL_POSITION_NED, above the start [m]
    max_altitude_m: float = 0.0
    plant_time_s: float = 0.0             # of the last LOCAL_POSITION_NED
    failsafe: bool = False                # a failsafe STATUSTEXT, or MAV_STATE_CRITICAL while armed
    modes: list[str] = field(default_factory=list)        # "t s: MODE" on every change
    statustexts: list[str] = field(default_factory=list)

    @property
    def landed_and_disarmed(self) -> bool:
        on_ground = self.landed_state in (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_UNDEFINED)
        return (self.mode is not None and not self.armed and on_ground
                and math.isfinite(self.altitude_m) and self.altitude_m < ON_GROUND_ALTITUDE_M)

    def final(self) -> dict:
        return {"armed": self.armed, "mode": self.mode, "landed_state": self.landed_state,
                "altitude_m": self.altitude_m, "max_altitude_m": self.max_altitude_m,
                "plant_time_s": self.plant_time_s, "landed_and_disarmed": self.landed_and_disarmed}


class GroundStation:
    """Listens on `port`; `watch` holds the state, `wait_for(predicate, timeout)` waits on it."""

    def __init__(self, conn: MavConnection) -> None:
        self.conn = conn
        self.watch = VehicleWatch()
        self._changed = asyncio.Condition()
        self._task: asyncio.Task | None = None

    @classmethod
    async def open(cls, port: int) -> "GroundStation":
        conn = await MavConnection.open(f"udpin:127.0.0.1:{port}", sysid=GCS_SYSID, compid=CLIENT_COMPID,
                                        partner=Partner.FIRST)
        station = cls(conn)
        station._task = asyncio.create_task(station._receive())
        return station

    async def _receive(self) -> None:
        handlers = {mavlink.MAVLink_heartbeat_message: self._heartbeat,
                    mavlink.MAVLink_extended_sys_state_message: self._ext_state,
                    mavlink.MAVLink_local_position_ned_message: self._position,
                    mavlink.MAVLink_statustext_message: self._statustext}
        while True:
            try:
                items = await self.conn.recv()
            except EndpointClosed:
                return
            for msg in items:
                handler = handlers.get(type(msg))
                if handler is not None and msg.get_srcSystem() == PX4_SYSID and msg.get_srcComponent() == PX4_COMPID:
                    handler(msg)
            async with self._changed:
                self._changed.notify_all()

    def _heartbeat(self, msg) -> None:
        w, hb = self.watch, decode_heartbeat(msg)
        label = hb.mode.label if hb.mode is not None else f"custom {hb.custom_mode:#x}"
        if label != w.mode:
            w.modes.append(f"{w.plant_time_s:.2f} s: {label}")
        w.mode, w.armed, w.system_status = label, hb.armed, hb.system_status
        w.ever_armed |= hb.armed
        w.failsafe |= hb.armed and hb.system_status == mavlink.MAV_STATE_CRITICAL

    def _ext_state(self, msg) -> None:
        self.watch.landed_state = msg.landed_state

    def _position(self, msg) -> None:
        w = self.watch
        w.altitude_m = -float(msg.z)
        w.max_altitude_m = max(w.max_altitude_m, w.altitude_m)
        w.plant_time_s = msg.time_boot_ms * 1e-3

    def _statustext(self, msg) -> None:
        text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
        w = self.watch
        if len(w.statustexts) < MAX_TEXTS:
            w.statustexts.append(f"{w.plant_time_s:.2f} s: {text}")
        w.failsafe |= text.startswith(FAILSAFE_TEXT)

    async def wait_for(self, predicate, timeout_s: float) -> bool:
        """True once predicate(watch) holds, False after timeout_s of wall time."""
        try:
            async with asyncio.timeout(timeout_s):
                async with self._changed:
                    await self._changed.wait_for(lambda: predicate(self.watch))
            return True
        except TimeoutError:
            return False

    async def close(self) -> None:
        """Close the link; the receiver ends on it (EndpointClosed) and is awaited, not cancelled."""
        self.conn.close()
        if self._task is not None:
            await self._task
