"""PX4's commander for the plant: arming, flight modes, offboard rules and failsafe, as a pure state machine.

No socket, no clock: the server feeds `Commander.handle(t, event)` with the simulated time [s] and one event,
and sends what the returned `Reply` says (a COMMAND_ACK result for command events, STATUSTEXTs). Everything it
does is PX4 v1.14's `Commander.cpp` / `offboardCheck.cpp` / failsafe framework, reduced to what a quadrotor without
RC, mission or GPS failures needs (px4-mavlink.md sections 2-3):

| state                 | event                    | condition                          | result / effect                          |
|-----------------------|--------------------------|------------------------------------|------------------------------------------|
| disarmed              | SetMode(m)               | m supported                        | ACCEPTED, mode = m (always, PX4)         |
| armed                 | SetMode(OFFBOARD)        | no offboard signal                 | TEMPORARILY_REJECTED, "Switching to ..." |
| armed                 | SetMode(m)               | m supported, can run               | ACCEPTED, mode = m, failsafe cleared     |
| any                   | SetMode(m)               | m not supported by the plant       | TEMPORARILY_REJECTED, "Switching to ..." |
| disarmed              | Arm                      | OFFBOARD, no signal, not forced    | TEMPORARILY_REJECTED, "Arming denied: No offboard signal" |
| disarmed              | Arm                      | Land or Return, not forced         | TEMPORARILY_REJECTED, "Arming denied: ..." |
| disarmed              | Arm                      | Mission without a valid mission    | TEMPORARILY_REJECTED, "Arming denied: ..." |
| disarmed              | Arm                      | otherwise                          | ACCEPTED, armed, "Armed by external command" |
| armed                 | Disarm                   | landed or forced                   | ACCEPTED, disarmed                        |
| armed                 | Disarm                   | in air, not forced                 | TEMPORARILY_REJECTED, "Disarming denied: not landed" |
| armed, OFFBOARD       | Tick                     | no setpoint for COM_OF_LOSS_T      | failsafe: Hold for COM_FAIL_ACT_T, then COM_OBL_RC_ACT |
| armed, taken off      | Tick                     | landed for COM_DISARM_LAND         | disarmed "by landing"                     |
| armed, not taken off  | Tick                     | armed for COM_DISARM_PRFLT         | disarmed "by auto preflight disarming"    |
| AUTO_TAKEOFF          | TakeoffDone              |                                    | mode = Hold (the navigator's loiter)      |
| armed                 | NavigatorMode(m)         |                                    | mode = m (a mission's RTL item: Return)  |
| armed                 | Disarm (any cause)       |                                    | mode = the last mode set that allows arming |
| any                   | Terminate                | the simulated state broke          | disarmed, CRITICAL until the next Arm     |

After a disarm the mode returns to the last mode the user selected that allows arming and is not Takeoff
(PX4 UserModeIntention::onDisarm, `_nav_state_after_disarming`; Hold at boot), so a vehicle that landed in Land,
Return or a mission's land item can be armed again at once; the modes that prevent arming are PX4's
(mode_util::getModeRequirements: Land, Return; Mission needs a valid mission).

Deliberate differences from PX4, all documented in docs/sitl-plant.md: the plant flies only OFFBOARD, Hold,
Position (as Hold: there are no sticks), Mission, Return, Land and Takeoff, so other modes are refused even
while disarmed; a failsafe makes its mode the user's mode (so in the air a resumed stream does not return to
OFFBOARD by itself).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace

from mavlink_bridge.codec import mavlink
from mavlink_bridge.px4 import COM_DISARM_LAND_S, COM_DISARM_PRFLT_S, COM_OF_LOSS_T_S, MainMode, Px4Mode

__all__ = ["Arm", "Commander", "CommanderParams", "Disarm", "Event", "FailsafeAction", "Land", "NavigatorMode",
           "OffboardSetpoint", "Reply", "SetMode", "SetpointKind", "StatusText", "SUPPORTED_MODES", "Takeoff",
           "TakeoffDone", "Terminate", "Tick"]


class FailsafeAction(enum.IntEnum):
    """COM_OBL_RC_ACT values (failsafe/failsafe.cpp fromOffboardLossActParam) the plant can fly."""

    POSITION = 0
    LAND = 4
    HOLD = 5
    DISARM = 7


class SetpointKind(enum.Enum):
    """What an accepted offboard setpoint controls (PX4's offboard_control_mode flags)."""

    POSITION = "position"            # SET_POSITION_TARGET_LOCAL_NED, any position/velocity/acceleration mask
    ATTITUDE = "attitude"            # SET_ATTITUDE_TARGET type_mask 7
    BODY_RATE = "body_rate"          # SET_ATTITUDE_TARGET type_mask 128
    ACTUATOR = "actuator"            # SET_ACTUATOR_CONTROL_TARGET group 0 (PX4 <= v1.13)


# PX4's COM_FAIL_ACT_T default is 5 s (Hold, then the action); the plant lands at once by default, which is what
# px4_offboard_check expects (leave OFFBOARD within 1.5 s) and what a dead companion computer needs.
DEFAULT_FAILSAFE_HOLD_DELAY_S = 0.0


@dataclass(frozen=True)
class CommanderParams:
    """The commander's PX4 parameters (names in the comments); PARAM_SET replaces the whole set."""

    of_loss_t_s: float = COM_OF_LOSS_T_S                       # COM_OF_LOSS_T [s]
    failsafe_action: FailsafeAction = FailsafeAction.LAND      # COM_OBL_RC_ACT
    failsafe_hold_delay_s: float = DEFAULT_FAILSAFE_HOLD_DELAY_S  # COM_FAIL_ACT_T [s]
    disarm_land_s: float = COM_DISARM_LAND_S                   # COM_DISARM_LAND [s], <= 0 disables
    disarm_preflight_s: float = COM_DISARM_PRFLT_S             # COM_DISARM_PRFLT [s], <= 0 disables


# --- events ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Arm:
    """COMPONENT_ARM_DISARM param1 = 1; `force` when param2 = 21196 (skips the pre-arm checks)."""
    force: bool = False


@dataclass(frozen=True)
class Disarm:
    """COMPONENT_ARM_DISARM param1 = 0; `force` when param2 = 21196 (disarms in the air)."""
    force: bool = False


@dataclass(frozen=True)
class SetMode:
    """DO_SET_MODE: param1 base_mode, param2 custom main mode, param3 custom sub mode."""
    base_mode: int
    main: int
    sub: int = 0


@dataclass(frozen=True)
class Takeoff:
    """NAV_TAKEOFF: switch to AUTO.TAKEOFF (the altitude is the flight task's business)."""


@dataclass(frozen=True)
class Land:
    """NAV_LAND: switch to AUTO.LAND."""


@dataclass(frozen=True)
class NavigatorMode:
    """The navigator hands over to another mode (a mission's RETURN_TO_LAUNCH item: Return), as PX4's navigator
    does through a vehicle command; not a user's choice, so the mode after a disarm does not change."""
    mode: Px4Mode


@dataclass(frozen=True)
class OffboardSetpoint:
    """An accepted (valid) offboard setpoint message: the proof of life, in any mode."""
    kind: SetpointKind


@dataclass(frozen=True)
class Tick:
    """Time passes; `landed` is the land detector's verdict now."""
    landed: bool


@dataclass(frozen=True)
class TakeoffDone:
    """The takeoff flight task reached its altitude."""


@dataclass(frozen=True)
class Terminate:
    """The vehicle cannot go on (the plant's simulated state stopped being finite): disarm at once wherever it is,
    like PX4's flight termination, and report MAV_STATE_CRITICAL. Unlike PX4 (latched until reboot) the next
    successful arming clears it, since the plant has put the vehicle back on the ground."""
    reason: str


Event = (Arm | Disarm | SetMode | Takeoff | Land | OffboardSetpoint | Tick | TakeoffDone | Terminate
         | NavigatorMode)
COMMAND_EVENTS = (Arm, Disarm, SetMode, Takeoff, Land)


@dataclass(frozen=True)
class StatusText:
    severity: int        # MAV_SEVERITY
    text: str


@dataclass(frozen=True)
class Reply:
    """`result` is the MAV_RESULT of a command event (None for the others); `texts` go out as STATUSTEXT."""
    result: int | None = None
    texts: tuple[StatusText, ...] = ()


# Modes the plant flies (see the module docstring).
SUPPORTED_MODES = frozenset({Px4Mode.OFFBOARD, Px4Mode.AUTO_LOITER, Px4Mode.POSCTL, Px4Mode.AUTO_LAND,
                             Px4Mode.AUTO_TAKEOFF, Px4Mode.AUTO_MISSION, Px4Mode.AUTO_RTL})
# PX4's mode_util::nav_state_names, used in "Switching to %s is currently not available".
_MODE_NAMES = {Px4Mode.MANUAL: "Manual", Px4Mode.ALTCTL: "Altitude", Px4Mode.POSCTL: "Position",
               Px4Mode.ACRO: "Acro", Px4Mode.OFFBOARD: "Offboard", Px4Mode.STABILIZED: "Stabilized",
               Px4Mode.AUTO_READY: "Ready", Px4Mode.AUTO_TAKEOFF: "Takeoff", Px4Mode.AUTO_LOITER: "Hold",
               Px4Mode.AUTO_MISSION: "Mission", Px4Mode.AUTO_RTL: "Return", Px4Mode.AUTO_LAND: "Land",
               Px4Mode.AUTO_PRECLAND: "Precision Land"}
# PX4 sets mode_req_prevent_arming for Land and Return (mode_util::getModeRequirements; also Descend, Orbit,
# Follow Target, Precision Land, which the plant does not fly).
_PREVENT_ARMING = frozenset({Px4Mode.AUTO_LAND, Px4Mode.AUTO_RTL})
_ACTION_MODE = {FailsafeAction.POSITION: Px4Mode.POSCTL, FailsafeAction.LAND: Px4Mode.AUTO_LAND,
                FailsafeAction.HOLD: Px4Mode.AUTO_LOITER}

_OK, _REJECTED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
_CRIT, _INFO = mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_INFO


def mode_name(mode: Px4Mode) -> str:
    return _MODE_NAMES.get(mode, mode.label)


@dataclass
class Commander:
    """Arming state, flight mode, failsafe and land state of the vehicle; see the module docstring's table."""

    params: CommanderParams = field(default_factory=CommanderParams)
    mode: Px4Mode = Px4Mode.AUTO_LOITER      # PX4 >= 1.14 starts in Hold
    armed: bool = False
    failsafe: bool = False                   # a failsafe action is in charge (vehicle_status.failsafe)
    terminated: bool = False                 # disarmed by Terminate; CRITICAL until the next arming
    landed: bool = True                      # land detector; PX4 starts landed
    taken_off: bool = False                  # _have_taken_off_since_arming
    last_setpoint_t: float | None = None     # time of the last accepted offboard setpoint [s]
    last_setpoint_kind: SetpointKind | None = None
    rtl_landing: bool = False                # Return in its final descent (EXTENDED_SYS_STATE says LANDING)
    mission_valid: bool = False              # the navigator has a mission to fly (mode_req_mission)
    mode_after_disarm: Px4Mode = Px4Mode.AUTO_LOITER   # PX4's _nav_state_after_disarming
    _armed_t: float = 0.0
    _landed_t: float = 0.0                   # when the land detector last said landed after being in the air
    _failsafe_t: float = 0.0
    _failsafe_pending: bool = False          # holding during COM_FAIL_ACT_T before the action

    # --- the one entry point ---------------------------------------------------------------------------------
    def handle(self, t: float, event: Event) -> Reply:
        """Apply one event at simulated time t [s]; the reply holds the ACK result of a command and STATUSTEXTs."""
        if isinstance(event, Tick):
            return Reply(None, self._tick(t, event.landed))
        if isinstance(event, OffboardSetpoint):
            self.last_setpoint_t, self.last_setpoint_kind = t, event.kind
            return Reply()
        if isinstance(event, TakeoffDone):
            if self.mode is Px4Mode.AUTO_TAKEOFF:
                self.mode = Px4Mode.AUTO_LOITER
            return Reply()
        if isinstance(event, NavigatorMode):
            if self.armed:
                self.mode = event.mode
            return Reply()
        if isinstance(event, Terminate):
            reply = self._disarm(True, event.reason)
            self.terminated = True
            return Reply(None, reply.texts)
        if isinstance(event, Arm):
            return self._arm(t, event.force)
        if isinstance(event, Disarm):
            return self._disarm(event.force)
        if isinstance(event, SetMode):
            return self._set_mode_command(t, event)
        if isinstance(event, Takeoff):
            return self._change_mode(t, Px4Mode.AUTO_TAKEOFF)
        if isinstance(event, Land):
            reply = self._change_mode(t, Px4Mode.AUTO_LAND)
            if reply.result == _OK:
                return Reply(_OK, (StatusText(_INFO, "Landing at current position"),))
            return reply
        raise TypeError(f"commander: not an event: {event!r}")

    # --- what the HEARTBEAT and EXTENDED_SYS_STATE report ---------------------------------------------------
    def offboard_signal(self, t: float) -> bool:
        """offboardCheck.cpp: a valid setpoint newer than COM_OF_LOSS_T."""
        return self.last_setpoint_t is not None and t - self.last_setpoint_t < self.params.of_loss_t_s

    @property
    def system_status(self) -> int:
        """MAV_STATE as PX4's HEARTBEAT stream sets it: STANDBY disarmed, ACTIVE armed, CRITICAL armed in failsafe;
        CRITICAL after a Terminate until the next arming."""
        if self.terminated:
            return mavlink.MAV_STATE_CRITICAL
        if not self.armed:
            return mavlink.MAV_STATE_STANDBY
        return mavlink.MAV_STATE_CRITICAL if self.failsafe else mavlink.MAV_STATE_ACTIVE

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode from vehicle_control_mode, as streams/HEARTBEAT.hpp builds it."""
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode.main == MainMode.AUTO:
            flags |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                      | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        elif self.mode is Px4Mode.POSCTL:
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode is Px4Mode.OFFBOARD and self.last_setpoint_kind in (SetpointKind.POSITION,
                                                                           SetpointKind.ATTITUDE):
            flags |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED   # attitude control is on in these offboard modes
        return flags

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE."""
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Px4Mode.AUTO_TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode is Px4Mode.AUTO_LAND or (self.mode is Px4Mode.AUTO_RTL and self.rtl_landing):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def status_key(self) -> tuple:
        """Changes exactly when the HEARTBEAT's base_mode, custom_mode or system_status can change (cheap to
        compare: the server sends a HEARTBEAT at once when it changes)."""
        kind = self.last_setpoint_kind if self.mode is Px4Mode.OFFBOARD else None
        return self.mode, self.armed, self.failsafe, self.terminated, kind

    # --- arming ----------------------------------------------------------------------------------------------
    def _arm(self, t: float, force: bool) -> Reply:
        if self.armed:
            return Reply(_OK)                          # TRANSITION_NOT_CHANGED is ACKed ACCEPTED
        if not force:
            if self.mode is Px4Mode.OFFBOARD and not self.offboard_signal(t):
                return Reply(_REJECTED, (StatusText(_CRIT, "Arming denied: No offboard signal"),))
            if self.mode in _PREVENT_ARMING:
                return Reply(_REJECTED, (StatusText(_CRIT, "Arming denied: Mode not suitable for arming"),))
            if self.mode is Px4Mode.AUTO_MISSION and not self.mission_valid:
                return Reply(_REJECTED, (StatusText(_CRIT, "Arming denied: No valid mission"),))
        self.armed, self.taken_off, self._armed_t, self.terminated = True, False, t, False
        return Reply(_OK, (StatusText(_INFO, "Armed by external command"),))

    def _disarm(self, force: bool, reason: str = "external command") -> Reply:
        if not self.armed:
            return Reply(_OK)
        if not force and not self.landed:
            return Reply(_REJECTED, (StatusText(_CRIT, "Disarming denied: not landed"),))
        self.armed = self.taken_off = False
        self.failsafe = self._failsafe_pending = False
        self.mode = self.mode_after_disarm          # UserModeIntention::onDisarm
        return Reply(_OK, (StatusText(_INFO, f"Disarmed by {reason}"),))

    # --- modes -----------------------------------------------------------------------------------------------
    def _set_mode_command(self, t: float, event: SetMode) -> Reply:
        if not event.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            # PX4 maps bare base-mode requests to Mission / Position / Stabilized / Manual, none of which the
            # plant flies, or changes nothing.
            if event.base_mode & (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED):
                return Reply(_REJECTED, (StatusText(_CRIT, "Unsupported mode request without a custom mode"),))
            return Reply(_OK)
        if event.main == MainMode.AUTO and event.sub == 0:
            mode = Px4Mode.AUTO_MISSION                # Commander.cpp: AUTO without sub mode means Mission
        else:
            try:
                mode = Px4Mode.from_main_sub(event.main, event.sub)
            except ValueError:
                what = "auto mode" if event.main == MainMode.AUTO else "mode"
                return Reply(_REJECTED, (StatusText(_CRIT, f"Unsupported {what}"),))
        return self._change_mode(t, mode)

    def _change_mode(self, t: float, mode: Px4Mode) -> Reply:
        """UserModeIntention::change: always while disarmed, while armed only if the mode can run."""
        can_run = mode in SUPPORTED_MODES and (not self.armed or (
            (mode is not Px4Mode.OFFBOARD or self.offboard_signal(t))
            and (mode is not Px4Mode.AUTO_MISSION or self.mission_valid)))
        if not can_run:
            return Reply(_REJECTED, (StatusText(_CRIT, f"Switching to {mode_name(mode)} is currently not available"),))
        self.mode = mode
        if mode not in _PREVENT_ARMING and mode is not Px4Mode.AUTO_TAKEOFF:
            self.mode_after_disarm = mode
        self.failsafe = self._failsafe_pending = False    # a mode change is a user takeover of a failsafe
        return Reply(_OK)

    # --- time ------------------------------------------------------------------------------------------------
    def _tick(self, t: float, landed: bool) -> tuple[StatusText, ...]:
        texts = self._land_detector(t, landed)
        if self.armed:
            texts += self._failsafe_update(t)
        if self.armed:
            texts += self._auto_disarm(t)
        return texts

    def _land_detector(self, t: float, landed: bool) -> tuple[StatusText, ...]:
        if landed == self.landed:
            return ()
        self.landed = landed
        if landed:
            self._landed_t = t
            return (StatusText(_INFO, "Landing detected"),) if self.armed else ()
        if self.armed and not self.taken_off:
            self.taken_off = True
            return (StatusText(_INFO, "Takeoff detected"),)
        return ()

    def _failsafe_update(self, t: float) -> tuple[StatusText, ...]:
        p = self.params
        if self._failsafe_pending:
            if t - self._failsafe_t < p.failsafe_hold_delay_s:
                return ()
            return self._failsafe_act()
        if self.mode is not Px4Mode.OFFBOARD or self.offboard_signal(t):
            return ()
        self.failsafe, self._failsafe_t = True, t
        if p.failsafe_hold_delay_s > 0.0 and p.failsafe_action is not FailsafeAction.HOLD:
            self.mode, self._failsafe_pending = Px4Mode.AUTO_LOITER, True
            return (StatusText(_CRIT, f"Failsafe: offboard signal lost, holding for {p.failsafe_hold_delay_s:g} s"),)
        return (StatusText(_CRIT, "Failsafe: offboard signal lost"),) + self._failsafe_act()

    def _failsafe_act(self) -> tuple[StatusText, ...]:
        self._failsafe_pending = False
        action = self.params.failsafe_action
        if action is FailsafeAction.DISARM:
            return (StatusText(_CRIT, "Failsafe: action: Disarm"),) + self._disarm(True, "failsafe").texts
        self.mode = _ACTION_MODE[action]
        return (StatusText(_CRIT, f"Failsafe: action: {mode_name(self.mode)}"),)

    def _auto_disarm(self, t: float) -> tuple[StatusText, ...]:
        """Commander::handleAutoDisarm: after landing (COM_DISARM_LAND) or without take-off (COM_DISARM_PRFLT)."""
        p = self.params
        if self.taken_off:
            if p.disarm_land_s > 0.0 and self.landed and t - self._landed_t >= p.disarm_land_s:
                return self._disarm(True, "landing").texts
        elif p.disarm_preflight_s > 0.0 and t - self._armed_t >= p.disarm_preflight_s:
            return self._disarm(True, "auto preflight disarming").texts
        return ()

    def with_params(self, **changes) -> None:
        """Replace some parameters (PARAM_SET), e.g. `with_params(of_loss_t_s=0.5)`."""
        self.params = replace(self.params, **changes)
