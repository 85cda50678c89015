"""PX4's MAVLink conventions: custom modes, ids and the timing constants of its commander.

Sources (see ../shared/reference/px4-mavlink.md): `src/modules/commander/px4_custom_mode.h` for the mode union
(custom_mode = main << 16 | sub << 24), `commander_params.c` for COM_OF_LOSS_T and COM_DISARM_PRFLT,
`mavlink_main.cpp` for the heartbeat rate and the SITL ports, MAVSDK for command timeouts and retries.
"""
from __future__ import annotations

import enum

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
