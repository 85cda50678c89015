"""PX4's MAVLink conventions: custom modes, ids and the timing constants of its commander.

Sources (see ../shared/reference/px4-mavlink.md): `src/modules/commander/px4_custom_mode.h` for the mode union
(custom_mode = main << 16 | sub << 24), `commander_params.c` for COM_OF_LOSS_T and COM_DISARM_PRFLT,
`mavlink_main.cpp` for the heartbeat rate and the SITL ports, MAVSDK for command timeouts and retries,
`streams/HEARTBEAT.hpp` for the heartbeat helpers at the end.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from mavlink_bridge.codec import mavlink as M

# --- ids and ports (PX4 SITL instance 0) --------------------------------------------------------------------------
PX4_SYSID = 1                    # MAV_SYS_ID = px4_instance + 1
PX4_COMPID = 1                   # MAV_COMP_ID_AUTOPILOT1
OFFBOARD_LOCAL_PORT = 14580      # PX4 binds this (onboard / API link) ...
OFFBOARD_REMOTE_PORT = 14540     # ... and sends to this, where MAVSDK and our offboard app listen
GCS_LOCAL_PORT = 18570           # GCS link, PX4 side
GCS_REMOTE_PORT = 14550          # QGroundControl listens here
CLIENT_SYSID = 245               # MAVSDK's default ground-station ids, what our offboard app uses (never 1/1)
CLIENT_COMPID = 190

# --- timing (named after the PX4 parameter or source they come from) ----------------------------------------------
HEARTBEAT_PERIOD_S = 1.0         # configure_stream("HEARTBEAT", 1.0f)
COM_OF_LOSS_T_S = 1.0            # offboard signal lost after this long without a setpoint (commander_params.c)
COM_DISARM_PRFLT_S = 10.0        # auto-disarm when armed on the ground without take-off
COM_DISARM_LAND_S = 2.0          # auto-disarm this long after landing is detected
PARTNER_LATCH_ANY_HOST_S = 3.0   # PX4 latches a non-localhost UDP partner only after this (mavlink_receiver.cpp)
COMMAND_ACK_TIMEOUT_S = 0.5      # MAVSDK: 0.5 s per attempt ...
COMMAND_RETRIES = 3              # ... and 3 attempts (MavlinkCommandSender)
ARM_FORCE_MAGIC = 21196          # COMPONENT_ARM_DISARM param2 that forces (dis)arming


class MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE_LEGACY = 8


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9
    VTOL_TAKEOFF = 10


class Px4Mode(enum.Enum):
    """A PX4 flight mode as (main, sub); `.custom_mode` is the HEARTBEAT custom_mode value."""

    MANUAL = (MainMode.MANUAL, 0)
    ALTCTL = (MainMode.ALTCTL, 0)
    POSCTL = (MainMode.POSCTL, 0)
    ACRO = (MainMode.ACRO, 0)
    OFFBOARD = (MainMode.OFFBOARD, 0)
    STABILIZED = (MainMode.STABILIZED, 0)
    AUTO_READY = (MainMode.AUTO, AutoSubMode.READY)
    AUTO_TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    AUTO_LOITER = (MainMode.AUTO, AutoSubMode.LOITER)     # "Hold"
    AUTO_MISSION = (MainMode.AUTO, AutoSubMode.MISSION)
    AUTO_RTL = (MainMode.AUTO, AutoSubMode.RTL)
    AUTO_LAND = (MainMode.AUTO, AutoSubMode.LAND)
    AUTO_PRECLAND = (MainMode.AUTO, AutoSubMode.PRECLAND)

    @property
    def main(self) -> int:
        return int(self.value[0])

    @property
    def sub(self) -> int:
        return int(self.value[1])

    @property
    def custom_mode(self) -> int:
        """px4_custom_mode union: reserved uint16, main_mode uint8, sub_mode uint8 (little-endian)."""
        return (self.main << 16) | (self.sub << 24)

    @property
    def label(self) -> str:
        """PX4's display name, e.g. 'OFFBOARD', 'AUTO.LOITER'."""
        return self.name.replace("AUTO_", "AUTO.", 1)

    @classmethod
    def from_main_sub(cls, main: int, sub: int = 0) -> "Px4Mode":
        """The mode for a DO_SET_MODE (param2 = main, param3 = sub); ValueError if PX4 has no such mode."""
        if main != MainMode.AUTO:
            sub = 0      # PX4 ignores the sub mode outside AUTO (POSCTL.ORBIT aside, not modelled)
        for mode in cls:
            if mode.main == int(main) and mode.sub == int(sub):
                return mode
        raise ValueError(f"no PX4 mode with main {main} sub {sub}")

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "Px4Mode":
        return cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


# --- HEARTBEAT (src/modules/mavlink/streams/HEARTBEAT.hpp) ---------------------------------------------------------
_MANUAL = M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
_STABILIZE = M.MAV_MODE_FLAG_STABILIZE_ENABLED
_AUTO = M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
# base_mode bits PX4 adds from vehicle_control_mode: manual control -> MANUAL_INPUT, attitude control -> STABILIZE,
# auto -> AUTO|STABILIZE|GUIDED. ACRO controls rates only. OFFBOARD has attitude control for every setpoint type
# except body rates, where PX4 leaves STABILIZE out; clients read only bits 1, 128 and 32 (MAVSDK system_impl.cpp).
_MODE_FLAGS = {MainMode.MANUAL: _MANUAL | _STABILIZE, MainMode.ALTCTL: _MANUAL | _STABILIZE,
               MainMode.POSCTL: _MANUAL | _STABILIZE, MainMode.ACRO: _MANUAL, MainMode.OFFBOARD: _STABILIZE,
               MainMode.STABILIZED: _MANUAL | _STABILIZE, MainMode.RATTITUDE_LEGACY: _MANUAL | _STABILIZE,
               MainMode.AUTO: _AUTO}


@dataclass(frozen=True, slots=True)
class Px4Heartbeat:
    """What a PX4-style HEARTBEAT says. `mode` is None when custom_mode is not a PX4 mode (or not enabled)."""

    mode: Px4Mode | None
    armed: bool
    system_status: int          # MAV_STATE
    custom_mode: int
    base_mode: int
    mav_type: int
    autopilot: int


def heartbeat(mode: Px4Mode, armed: bool, system_status: int | None = None, *,
              mav_type: int = M.MAV_TYPE_QUADROTOR) -> M.MAVLink_heartbeat_message:
    """PX4's HEARTBEAT for (mode, armed); system_status defaults to ACTIVE when armed, STANDBY when not
    (CRITICAL, armed in failsafe, is the caller's to pass)."""
    base_mode = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _MODE_FLAGS[MainMode(mode.main)]
    if armed:
        base_mode |= M.MAV_MODE_FLAG_SAFETY_ARMED
    if system_status is None:
        system_status = M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY
    return M.MAVLink_heartbeat_message(mav_type, M.MAV_AUTOPILOT_PX4, base_mode, mode.custom_mode, system_status, 3)


def decode_heartbeat(msg: M.MAVLink_heartbeat_message) -> Px4Heartbeat:
    """(mode, armed, ...) of a HEARTBEAT, read as MAVSDK does: armed from SAFETY_ARMED, the mode from custom_mode."""
    mode = None
    if msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        try:
            mode = Px4Mode.from_custom_mode(msg.custom_mode)
        except ValueError:
            mode = None
    return Px4Heartbeat(mode=mode, armed=bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED),
                        system_status=msg.system_status, custom_mode=msg.custom_mode, base_mode=msg.base_mode,
                        mav_type=msg.type, autopilot=msg.autopilot)
