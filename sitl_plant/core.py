"""One simulated vehicle without I/O: physics, commander, flight tasks, on-board controller, land detector and the
parameters that tune them. No socket, clock, thread or event loop: the server (`sitl_plant.server`) feeds it
physics steps, setpoints and commander events, and sends what it reports.

Stepping: `advance(n)` runs n physics steps of `dt`; the on-board controller runs at every control-tick boundary
(every `steps_per_tick` steps, 4 ms), the land detector and the commander after every chunk. Simulated time moves
only in `advance`, so lockstep is the server calling it once per accepted setpoint (`lockstep_steps` steps) and
real time is the server calling it once per wall tick (`steps_per_tick`).

Everything the vehicle says (STATUSTEXTs, arming, mode and failsafe changes) leaves as a `commander.Reply`
through `report(reply)`, and every physics advance through the hooks' `on_step(t, plant)`.

The non-finite rule: a state no longer finite after a physics chunk (a NaN or inf from a bug upstream, or a value
beyond float32 that no MAVLink field can carry) is reported (STATUSTEXT CRITICAL "Simulation: vehicle state not
finite"), the vehicle disarmed with system status CRITICAL and put back at rest on the ground below its last finite
position (z = 0, level, last finite yaw, motors stopped, on-board controller restarted).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.px4 import Px4Mode
from sitl_plant import commander, setpoints
from sitl_plant.battery import Battery
from sitl_plant.config import PlantConfig
from sitl_plant.flight_tasks import FlightTasks
from sitl_plant.land_detector import LandDetector
from sitl_plant.model import IDX_P, IDX_Q, IDX_U, Plant, resting_state
from sitl_plant.navigator import Home as NavHome
from sitl_plant.navigator import Navigator, nav_params
from sitl_plant.onboard import (CONTROL_PERIOD_S, IDLE, POSITION, SP_A, SP_P, SP_V, SP_YAW, OnboardController,
                                empty_setpoint)
from sitl_plant.params_protocol import INT32, PARAM_SPECS, ParamStore, commander_params, gains
from sitl_plant.vehicle.px4_control import (AttitudeGains, PositionGains, Px4ControlError, RateGains,
                                            hover_thrust_normalised)
from sitl_plant.vehicle.rotations import yaw_from_quat

# A state beyond float32 (MAVLink's float fields) is as broken as a NaN: MAVLink could not even carry it.
FLOAT32_MAX = float(np.finfo(np.float32).max)
NON_FINITE_TEXT = "Simulation: vehicle state not finite"
INT_PARAMS = frozenset(name for name, spec in PARAM_SPECS.items() if spec.kind == INT32)
MAV_RESULT_CANCELLED = 6          # MAVLink's MAV_RESULT_CANCELLED; not in pymavlink's common dialect


class PlantHook(Protocol):
    """What the core and the server call on a hook (the ground-truth logger, tests). Every hook class inherits
    this protocol, so the optional part has a default (a no-op) and the server calls it plainly."""

    def on_step(self, t: float, plant: Plant) -> None:
        """After every physics advance, at simulated time t [s]."""

    def on_event(self, t: float, text: str, level: str = "INFO") -> None:
        """Every STATUSTEXT and mode change."""

    def attach_battery(self, battery: Battery) -> None:
        """Once, when the core is built: the vehicle's battery, advanced before the hooks' `on_step`. Default:
        not recorded."""

    def on_parameters(self, t: float, values: dict[str, float], int_names: frozenset[str]) -> None:
        """At every arming, the PX4 parameters then in force (PX4 logs them at the start of its log). Default:
        not recorded."""


class VehicleCore:
    """The vehicle the server drives; `report` receives every commander reply (STATUSTEXTs, status changes)."""

    def __init__(self, config: PlantConfig, report: Callable[[commander.Reply], None] = lambda reply: None,
                 hooks: Sequence[PlantHook] = ()) -> None:
        self.config = config
        self.report = report
        self.hooks = tuple(hooks)
        self.params = config.true_params()
        faults = config.faults
        self.plant = Plant(self.params, dt=config.physics.dt_s, disturbance=config.disturbance,
                           x0=resting_state(1, config.initial.position_enu_m, config.initial.yaw_rad),
                           motor_effectiveness=faults.motor_effectiveness if faults.motor_fault else None,
                           motor_fault_t0_s=faults.motor_fault_t0_s)
        self.steps_per_tick = max(1, round(CONTROL_PERIOD_S / config.physics.dt_s))
        self.tick_s = self.steps_per_tick * config.physics.dt_s
        self.lockstep_steps = round(config.lockstep.period_s / config.physics.dt_s)   # per accepted setpoint
        initial = {"COM_OBL_RC_ACT": int(config.failsafe_action), "COM_FAIL_ACT_T": config.failsafe.hold_delay_s,
                   "COM_OF_LOSS_T": config.failsafe.offboard_loss_timeout_s,
                   "MPC_THR_HOVER": hover_thrust_normalised(self.params)}
        self.param_store = ParamStore({**initial, **config.params})
        values = self.param_store.values
        self.battery = Battery(values, self.params)   # advanced after every physics chunk, before the hooks
        self.advances = 0                             # physics chunks so far (a telemetry snapshot's age)
        for hook in self.hooks:                       # the ground-truth logger records it
            hook.attach_battery(self.battery)
        self.commander = commander.Commander(commander_params(values))
        self.onboard = self.new_onboard()
        self.tasks = FlightTasks(**_task_params(values))
        home = config.home
        self.navigator = Navigator(nav_params(values), NavHome(home.lat_deg, home.lon_deg, home.alt_amsl_m),
                                   self.tasks.land_speed)
        self.param_store.on_change = self._param_changed
        self.land_detector = LandDetector()
        self.offboard_sp: setpoints.Setpoint | None = None   # the last accepted offboard setpoint
        self.non_finite_states = 0        # physics chunks that ended non-finite (vehicle reset on the ground)
        self.gain_errors = 0              # parameter changes the on-board loops refused (ParamStore checks first)
        self._u_cmd = np.zeros(4)
        self._x_before = self.plant.x[0].copy()      # the state before the last physics chunk (finite)
        self._k_in_tick = 0
        self._mode_seen = self.commander.mode
        self._nav_mode_seen = self.commander.mode
        self._armed_seen = False

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.plant.t

    def new_onboard(self) -> OnboardController:
        values = self.param_store.values
        return OnboardController(self.params, gains(PositionGains, values), gains(AttitudeGains, values),
                                 gains(RateGains, values), values["MPC_THR_HOVER"])

    # --- inputs --------------------------------------------------------------------------------------------------
    def handle(self, event) -> commander.Reply:
        """A commander event now; an accepted Arm restarts the on-board loops. The reply is returned (the caller
        ACKs it) and not reported: the caller reports it after the ACK, as PX4 orders them."""
        was_armed = self.commander.armed
        reply = self.commander.handle(self.t, event)
        if isinstance(event, commander.Arm) and reply.result == M.MAV_RESULT_ACCEPTED:
            self.onboard.reset()
            if not was_armed:
                for hook in self.hooks:
                    hook.on_parameters(self.t, dict(self.param_store.values), INT_PARAMS)
        self._mission_activity()
        return reply

    def _mission_activity(self) -> None:
        """MISSION_CURRENT says ACTIVE from the moment an armed vehicle is in Mission (PX4), not a tick later."""
        c = self.commander
        if c.armed and c.mode is Px4Mode.AUTO_MISSION:
            self.navigator.activate()

    def accept_setpoint(self, sp: setpoints.Setpoint) -> None:
        """A valid offboard setpoint: the commander sees the stream, the on-board loops fly it from the next tick."""
        self.commander.handle(self.t, commander.OffboardSetpoint(sp.kind))
        self.offboard_sp = sp

    def takeoff_altitude(self, alt_amsl_m: float) -> str | None:
        """NAV_TAKEOFF's param7 [m AMSL] as PX4's navigator takes it (takeoff.cpp): a target not above
        home + MIS_TAKEOFF_ALT becomes MIS_TAKEOFF_ALT, with PX4's text when it was more than 0.1 m below; not
        finite: MIS_TAKEOFF_ALT ("Using default ..."); at most 100 m above home. The text to send, or None."""
        minimum = self.param_store.values["MIS_TAKEOFF_ALT"]
        if not math.isfinite(alt_amsl_m):
            self.tasks.takeoff_altitude_m = minimum
            return f"Using default takeoff altitude: {minimum:.2f} m"
        rel = alt_amsl_m - self.config.home.alt_amsl_m
        self.tasks.takeoff_altitude_m = min(max(rel, minimum), 100.0)
        return f"Using minimum takeoff altitude: {minimum:.2f} m" if rel < minimum - 0.1 else None

    def navigator_command(self, command: int, p: tuple) -> commander.Reply:
        """The commands PX4's commander and navigator answer together, by their rules (Commander.cpp,
        navigator_main.cpp): MISSION_START (Mission from param1, armed: ACCEPTED, else DENIED), DO_REPOSITION
        (Hold when param2 has MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, then the go-to while armed in the air),
        DO_SET_MISSION_CURRENT, DO_LAND_START (Mission from its marker; CANCELLED without one) and
        DO_CHANGE_SPEED (param2 [m/s] > 0, else back to MPC_XY_CRUISE)."""
        c, nav, t = self.commander, self.navigator, self.t
        if command == M.MAV_CMD_MISSION_START:
            if not nav.valid:
                return commander.Reply(M.MAV_RESULT_DENIED, (commander.StatusText(M.MAV_SEVERITY_CRITICAL,
                                                                      "Mission start denied! No valid mission"),))
            first = p[0]
            if not (math.isfinite(first) and -1 <= first < len(nav.items)):
                return commander.Reply(M.MAV_RESULT_DENIED)
            return self._start_mission(int(first) if first >= 0 else None)
        if command == M.MAV_CMD_DO_LAND_START:
            index = nav.land_start_index()
            if index is None:
                return commander.Reply(MAV_RESULT_CANCELLED, (commander.StatusText(M.MAV_SEVERITY_WARNING,
                                                                         "planned mission landing not available"),))
            return self._start_mission(index)
        if command == M.MAV_CMD_DO_REPOSITION:
            flags = p[1] if math.isfinite(p[1]) else 0.0
            texts: tuple = ()
            if int(flags + 1e-6) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                reply = c.handle(t, commander.SetMode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3))
                if reply.result != M.MAV_RESULT_ACCEPTED:
                    return commander.Reply(M.MAV_RESULT_TEMPORARILY_REJECTED,
                                     reply.texts + (commander.StatusText(M.MAV_SEVERITY_CRITICAL,
                                                                   "Reposition command rejected"),))
                texts = reply.texts
            if c.armed and not c.landed and c.mode is Px4Mode.AUTO_LOITER:
                nav.reposition(self.plant.x[0], p[4], p[5], p[6], p[0], p[3])
            return commander.Reply(M.MAV_RESULT_ACCEPTED, texts)
        if command == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = p[0]
            if math.isfinite(seq) and seq == -1:
                return commander.Reply(M.MAV_RESULT_ACCEPTED)
            ok = math.isfinite(seq) and seq == int(seq) and nav.set_current(int(seq))
            return commander.Reply(M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
        if command == M.MAV_CMD_DO_CHANGE_SPEED:
            nav.set_speed(p[1] if math.isfinite(p[1]) and p[1] > 0 else None)
            return commander.Reply(M.MAV_RESULT_ACCEPTED)
        raise ValueError(f"not a navigator command: {command}")

    def _start_mission(self, first: int | None) -> commander.Reply:
        """Commander's MISSION_START: Mission mode and armed (arming as the arming command would)."""
        c = self.commander
        mode = c.handle(self.t, commander.SetMode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4))
        if mode.result != M.MAV_RESULT_ACCEPTED:
            return commander.Reply(M.MAV_RESULT_DENIED, mode.texts)
        if first is not None:
            self.navigator.set_current(first)
        arm = self.handle(commander.Arm())
        if arm.result != M.MAV_RESULT_ACCEPTED:
            return commander.Reply(M.MAV_RESULT_DENIED, arm.texts)
        self._mission_activity()
        return commander.Reply(M.MAV_RESULT_ACCEPTED, mode.texts + arm.texts)

    def set_mission(self, items: list) -> None:
        """A completed upload (or a clear) of the mission list: the navigator flies it from its first item."""
        self.navigator.set_mission(items)
        self.commander.mission_valid = self.navigator.valid

    def mode_changed(self) -> Px4Mode | None:
        """The new mode once after it changed (the plant's own modes forget their state on OFFBOARD), else None."""
        mode = self.commander.mode
        if mode is self._mode_seen:
            return None
        self._mode_seen = mode
        if mode is Px4Mode.OFFBOARD:
            self.tasks.forget()
        return mode

    # --- stepping ------------------------------------------------------------------------------------------------
    def advance(self, n_steps: int) -> None:
        """n physics steps; the on-board controller runs at every tick boundary (every steps_per_tick steps)."""
        while n_steps > 0:
            if self._k_in_tick == 0:
                self._control_tick()
            chunk = min(n_steps, self.steps_per_tick - self._k_in_tick)
            self._x_before[:] = self.plant.x[0]
            self.plant.step(self._u_cmd, chunk)
            if not np.abs(self.plant.x[0]).max() <= FLOAT32_MAX:     # NaN compares false
                self._reset_non_finite()
            self._k_in_tick = (self._k_in_tick + chunk) % self.steps_per_tick
            n_steps -= chunk
            self._after_physics()

    def _control_tick(self) -> None:
        c = self.commander
        x = self.plant.x[0]
        landed = c.landed
        if not c.armed:
            mode, sp = IDLE, None
        elif c.mode is Px4Mode.OFFBOARD:
            sp_msg = self.offboard_sp
            mode, sp = (IDLE, None) if sp_msg is None else (sp_msg.control_mode, sp_msg.values)
        elif (kind := self._navigator_kind(c.mode)) is not None:
            mode, sp = self._navigator_setpoint(kind, x, landed)
        else:
            mode, sp, done = self.tasks.setpoint(c.mode, x, landed)
            if done:
                self.report(c.handle(self.t, commander.TakeoffDone()))
        if landed or mode == IDLE:
            self.onboard.reset()              # PX4 keeps its integrators at zero on the ground
        self._u_cmd = self.onboard.update(mode, sp if sp is not None else NO_SETPOINT, x, landed, self.tick_s)

    def _navigator_kind(self, mode: Px4Mode) -> str | None:
        """Which of the navigator's modes flies now: "mission", "rtl", "goto" (a go-to in Hold), or None."""
        if mode is not self._nav_mode_seen:
            self._nav_mode_seen = mode
            self.navigator.mode_changed()
            if mode is not Px4Mode.AUTO_LOITER:
                self.tasks.forget()             # a later Hold holds where it is entered
        if mode is Px4Mode.AUTO_MISSION:
            return "mission"
        if mode is Px4Mode.AUTO_RTL:
            return "rtl"
        if mode is Px4Mode.AUTO_LOITER and self.navigator.has_goto:
            return "goto"
        return None

    def _navigator_setpoint(self, kind: str, x: np.ndarray, landed: bool) -> tuple[int, np.ndarray | None]:
        nav = self.navigator
        fly = nav.step(kind, x, landed, self.tick_s)
        self.commander.rtl_landing = kind == "rtl" and nav.rtl_landing
        if kind == "goto":
            self.tasks.forget()                 # after the go-to, Hold holds where the vehicle then is
        if not fly:
            return IDLE, None
        p, v, a, yaw = nav.setpoint()
        sp = empty_setpoint()
        sp[SP_P], sp[SP_V], sp[SP_A], sp[SP_YAW] = p, v, a, yaw
        return POSITION, sp

    def navigator_events(self) -> list:
        """What the navigator has to say since the last call (missions' MISSION_CURRENT / ITEM_REACHED,
        texts), the Return a mission's RTL item asks for applied here."""
        out, self.navigator.outbox = self.navigator.outbox, []
        for event in out:
            if event[0] == "rtl":
                self.report(self.commander.handle(self.t, commander.NavigatorMode(Px4Mode.AUTO_RTL)))
        return [e for e in out if e[0] != "rtl"]

    def _after_physics(self) -> None:
        t = self.t
        # Plant.on_ground() for vehicle 0 with the ground on (always, here), without its array operations.
        landed = self.land_detector.update(t, self.plant.x[0, 2] <= 0.0)
        self.report(self.commander.handle(t, _TICK_LANDED if landed else _TICK_IN_AIR))
        if self._armed_seen and not self.commander.armed:
            self.navigator.on_disarm()
        self._armed_seen = self.commander.armed
        self.advances += 1
        self.battery.update(t, self.plant.x[0, IDX_U])
        for hook in self.hooks:
            hook.on_step(t, self.plant)

    def _reset_non_finite(self) -> None:
        """The non-finite rule (module docstring). The position and yaw are those before the chunk (the initial
        pose if even they are not finite)."""
        self.non_finite_states += 1
        last, initial = self._x_before, self.config.initial
        p = last[IDX_P] if np.isfinite(last[IDX_P]).all() else np.asarray(initial.position_enu_m)
        yaw = float(yaw_from_quat(last[IDX_Q]))
        yaw = yaw if math.isfinite(yaw) else initial.yaw_rad
        self.plant.set_state(resting_state(1, (p[0], p[1], 0.0), yaw))
        self._u_cmd = np.zeros(4)
        self.onboard = self.new_onboard()
        self.report(commander.Reply(M.MAV_RESULT_ACCEPTED, (commander.StatusText(M.MAV_SEVERITY_CRITICAL, NON_FINITE_TEXT),)))
        self.report(self.commander.handle(self.t, commander.Terminate("simulation fault")))

    def _param_changed(self, name: str, value: float) -> None:
        """Apply a new parameter value to the component that uses it."""
        values = self.param_store.values
        self.commander.params = commander_params(values)
        self.navigator.params = nav_params(values)
        for key, value in _task_params(values).items():
            setattr(self.tasks, key, value)
        try:
            self.onboard.set_gains(gains(PositionGains, values), gains(AttitudeGains, values),
                                   gains(RateGains, values), values["MPC_THR_HOVER"])
        except Px4ControlError:
            self.gain_errors += 1


def _task_params(values: dict[str, float]) -> dict[str, float]:
    return {"land_speed_m_s": values["MPC_LAND_SPEED"], "descent_speed_m_s": values["MPC_Z_VEL_MAX_DN"],
            "land_alt1_m": values["MPC_LAND_ALT1"], "land_alt2_m": values["MPC_LAND_ALT2"],
            "takeoff_speed_m_s": values["MPC_TKO_SPEED"], "takeoff_altitude_m": values["MIS_TAKEOFF_ALT"]}


NO_SETPOINT = np.full(23, np.nan)
_TICK_LANDED, _TICK_IN_AIR = commander.Tick(True), commander.Tick(False)
