"""The flight sequence of the offboard app as pure logic: phases, their timing, the vehicle's status, the landing.

No socket and no clock here: `offboard.flight.app` feeds telemetry and times in and acts on the answers, so every rule
below is tested without a vehicle. The sequence (px4-mavlink.md sections 3 and 9) is

| phase     | setpoint sent | leaves when                                   | next                       |
|-----------|---------------|-----------------------------------------------|----------------------------|
| CONFIGURE | none          | telemetry rates requested (SET_MESSAGE_INTERVAL) | PRESTREAM               |
| PRESTREAM | IDLE          | `prestream_s` of setpoints sent (proof of life) | OFFBOARD                 |
| OFFBOARD  | IDLE          | DO_SET_MODE OFFBOARD accepted                  | ARM                        |
| ARM       | IDLE          | COMPONENT_ARM_DISARM(1) accepted               | TAKEOFF (controller reset) |
| TAKEOFF   | CONTROL       | `takeoff_s` after the arming                   | TRACK                      |
| TRACK     | CONTROL       | `track_s` more                                 | shutdown (cause DONE)      |
| LAND      | HOLD          | landed or disarmed (`land_timeout_s`)          | DISARM                     |
| DISARM    | HOLD          | COMPONENT_ARM_DISARM(0) accepted or disarmed   | DONE                       |
| DONE      | none          |                                                |                            |

Setpoints start before the mode switch because PX4 refuses OFFBOARD (and arming in it) without a recent setpoint
stream (`offboardCheck.cpp`); they continue through the landing, because the setpoints are what advances the
plant's clock in lockstep (docs/lockstep.md) and a real PX4 ignores them outside OFFBOARD. HOLD repeats the last
command sent, so a refused mode switch never leaves the vehicle with zero thrust in the air.
"""
from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

from mavlink_bridge.codec import mavlink
from mavlink_bridge.px4 import Px4Mode, decode_heartbeat

# PX4 accepts OFFBOARD once the last setpoint is recent (offboardCheck.cpp); the v1.16 docs add that it engages
# "only after receiving the signal for more than a second" (docs.px4.io/v1.16/en/flight_modes/offboard.html), so
# stream for one second of vehicle time before asking.
PRESTREAM_S = 1.0
# Landing from the helix' top (~32 m) at PX4's slowest descent (MPC_LAND_SPEED 0.7 m/s all the way) takes ~46 s;
# allow twice that.
LAND_TIMEOUT_S = 90.0

MULTICOPTER_TYPES = frozenset({
    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR,
    mavlink.MAV_TYPE_TRICOPTER, mavlink.MAV_TYPE_DODECAROTOR, mavlink.MAV_TYPE_DECAROTOR,
    mavlink.MAV_TYPE_GENERIC_MULTIROTOR,
})
_AIRBORNE_STATES = frozenset({mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                              mavlink.MAV_LANDED_STATE_LANDING})
STATUSTEXT_KEPT = 8          # the last few vehicle messages, quoted when a command is refused


class Phase(enum.Enum):
    CONFIGURE = "configure"
    PRESTREAM = "prestream"
    OFFBOARD = "offboard"
    ARM = "arm"
    TAKEOFF = "takeoff"
    TRACK = "track"
    LAND = "land"
    DISARM = "disarm"
    DONE = "done"


class SetpointKind(enum.Enum):
    NONE = "none"          # nothing is streamed
    IDLE = "idle"          # zero thrust and torque / rates: proof of life on the ground
    CONTROL = "control"    # one controller step on the current estimate
    HOLD = "hold"          # the last command sent, re-stamped (stale telemetry, landing in PX4's Land mode)


SETPOINT_OF_PHASE: dict[Phase, SetpointKind] = {
    Phase.CONFIGURE: SetpointKind.NONE, Phase.PRESTREAM: SetpointKind.IDLE, Phase.OFFBOARD: SetpointKind.IDLE,
    Phase.ARM: SetpointKind.IDLE, Phase.TAKEOFF: SetpointKind.CONTROL, Phase.TRACK: SetpointKind.CONTROL,
    Phase.LAND: SetpointKind.HOLD, Phase.DISARM: SetpointKind.HOLD, Phase.DONE: SetpointKind.NONE,
}


@dataclass(frozen=True)
class FlightPlan:
    """How long each timed phase lasts [s of vehicle time]."""

    takeoff_s: float                  # from the arming to the start of the trajectory (WithTakeoff)
    track_s: float                    # the trajectory itself (the summary's tracking window)
    prestream_s: float = PRESTREAM_S
    land_timeout_s: float = LAND_TIMEOUT_S

    def __post_init__(self) -> None:
        for name in ("takeoff_s", "track_s", "prestream_s", "land_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"flight plan: {name}: must be a finite number >= 0, got {value!r}")

    def phase_after_arming(self, t_s: float) -> Phase:
        """TAKEOFF, TRACK or DONE at `t_s` seconds since the controller took over."""
        if t_s < self.takeoff_s:
            return Phase.TAKEOFF
        if t_s < self.takeoff_s + self.track_s:
            return Phase.TRACK
        return Phase.DONE

    @property
    def controlled_s(self) -> float:
        return self.takeoff_s + self.track_s


@dataclass
class VehicleStatus:
    """What the vehicle says about itself: HEARTBEAT, EXTENDED_SYS_STATE and STATUSTEXT, with arrival times [s]."""

    mav_type: int | None = None
    armed: bool = False                   # confirmed (on_heartbeat); heartbeat_armed is the last heartbeat's word
    heartbeat_armed: bool | None = None
    mode: Px4Mode | None = None           # None until a heartbeat, or for a custom mode PX4 does not define
    custom_mode: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    last_heartbeat_s: float | None = None
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=STATUSTEXT_KEPT))
    disarm_doubted: bool = False          # heartbeats say disarmed while the land detector says airborne

    @property
    def down(self) -> bool:
        """Disarmed, and the land detector (where the vehicle sends one) does not say airborne: what "landed and
        disarmed" may be claimed on."""
        return not self.armed and self.landed_state not in _AIRBORNE_STATES

    def on_heartbeat(self, msg, now_s: float, mode_gate=None) -> list[str]:
        """Take a HEARTBEAT; returns one line per change worth reporting ("armed", "mode AUTO.LAND").

        One heartbeat never changes `armed` (issue 17: a single forged or corrupted disarmed HEARTBEAT ended a
        flight as "landed and disarmed" with the vehicle hovering): a change needs two consecutive heartbeats
        saying it, or a disarm while the land detector says on ground, or the ACK of our own arm / disarm command
        (`on_arming_accepted`). A disarm from heartbeats alone is believed only if a second message agrees (issue
        28: a 50 Hz forged stream gave two in a row): the land detector (EXTENDED_SYS_STATE) must not say the
        vehicle is in the air; while it does, the heartbeats are set aside with one line. The first heartbeat is
        taken as it is. `heartbeat_armed` is the last one's word.
        `mode_gate(now_s, mode, custom_mode)` gives the mode to take (offboard.flight.core.supervisor.HeartbeatGate.mode)."""
        hb = decode_heartbeat(msg)
        mode, custom_mode = (hb.mode, hb.custom_mode) if mode_gate is None else mode_gate(now_s, hb.mode,
                                                                                            hb.custom_mode)
        first = self.last_heartbeat_s is None
        changes = []
        if first:
            self.armed = hb.armed
        elif hb.armed != self.armed and self._confirms(hb.armed):
            if not hb.armed and self.landed_state in _AIRBORNE_STATES:
                if not self.disarm_doubted:     # the land detector disagrees: not believed (said once per episode)
                    changes.append("HEARTBEATs say disarmed, the land detector says in the air: not believed")
                self.disarm_doubted = True
            else:
                changes += self.on_arming_accepted(hb.armed)
        if hb.armed == self.armed:
            self.disarm_doubted = False
        if first or custom_mode != self.custom_mode:
            changes.append(f"mode {mode.label if mode else f'custom {custom_mode:#x}'}")
        self.mode, self.custom_mode = mode, custom_mode
        self.mav_type, self.heartbeat_armed, self.last_heartbeat_s = hb.mav_type, hb.armed, now_s
        return changes

    def _confirms(self, armed: bool) -> bool:
        landed = self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        return self.heartbeat_armed == armed or (not armed and landed)

    def on_arming_accepted(self, armed: bool) -> list[str]:
        """The vehicle ACKed COMPONENT_ARM_DISARM (or heartbeats confirmed the change): `armed` takes effect."""
        if armed == self.armed:
            return []
        self.armed = armed
        return ["armed" if armed else "disarmed"]

    def on_extended_sys_state(self, msg) -> None:
        self.landed_state = msg.landed_state

    def on_statustext(self, msg) -> str:
        text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
        self.texts.append(text)
        return text

    @property
    def is_multicopter(self) -> bool:
        return self.mav_type in MULTICOPTER_TYPES

    @property
    def airborne(self) -> bool:
        """In the air by the land detector; without EXTENDED_SYS_STATE, an armed vehicle counts as airborne."""
        if self.landed_state == mavlink.MAV_LANDED_STATE_UNDEFINED:
            return self.armed
        return self.armed and self.landed_state in _AIRBORNE_STATES

    @property
    def on_ground(self) -> bool:
        return not self.armed or self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    def heartbeat_age_s(self, now_s: float) -> float:
        return math.inf if self.last_heartbeat_s is None else now_s - self.last_heartbeat_s


def type_refusal(status: VehicleStatus, target: tuple[int, int]) -> str | None:
    """Why the vehicle `target` (system, component) is not flown at all, or None: it is not a multicopter."""
    if status.is_multicopter:
        return None
    kind = mavlink.enums["MAV_TYPE"].get(status.mav_type)
    name = kind.name if kind is not None else f"MAV_TYPE {status.mav_type}"
    return f"vehicle {target[0]}/{target[1]} is {name}, not a multicopter: refusing to fly it"


def start_refusal(status: VehicleStatus) -> str | None:
    """Why a flight must not start against this vehicle, or None: one already armed (landing by its failsafe, or
    flown by another client) or in the air by its land detector is someone else's flight (issue 17: an app
    started during a failsafe landing "completed" a flight the vehicle never flew)."""
    mode = status.mode.label if status.mode else f"custom mode {status.custom_mode:#x}"
    if status.armed:
        return (f"the vehicle is already armed (mode {mode}): its failsafe or another client is flying it; "
                f"refusing to start a flight (start again once it has landed and disarmed)")
    if status.landed_state in _AIRBORNE_STATES:
        state = mavlink.enums["MAV_LANDED_STATE"][status.landed_state].name
        return (f"the vehicle's land detector says {state} (mode {mode}): refusing to start a flight (start again "
                f"once it has landed and disarmed)")
    return None


class ShutdownStep(enum.Enum):
    LAND = "land"                  # DO_SET_MODE AUTO.LAND (PX4's Land mode)
    WAIT_LANDED = "wait landed"    # until the land detector says on ground, or the auto-disarm
    DISARM = "disarm"              # COMPONENT_ARM_DISARM(0), only if still armed


def shutdown_plan(status: VehicleStatus, landing_in_progress: bool = False) -> tuple[ShutdownStep, ...]:
    """The steps that leave this vehicle on the ground and disarmed, for every shutdown cause alike."""
    if not status.armed:
        return ()
    if status.airborne:
        if landing_in_progress or status.mode is Px4Mode.AUTO_LAND:
            return ShutdownStep.WAIT_LANDED, ShutdownStep.DISARM
        return ShutdownStep.LAND, ShutdownStep.WAIT_LANDED, ShutdownStep.DISARM
    return (ShutdownStep.DISARM,)
