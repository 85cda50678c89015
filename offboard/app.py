"""The offboard app: fly a controller over MAVLink against PX4 or `sitl-plant` (issue 6; docs/offboard-app.md).

One asyncio `TaskGroup` holds the concurrent loops, each with one job:
- receive: datagrams -> messages -> estimator, vehicle status, command ACKs (one reader of the socket);
- heartbeat: our HEARTBEAT at 1 Hz of wall time (px4-mavlink.md section 1: a GCS-type client);
- control: one controller step and one setpoint per step, either at a fixed rate on a monotonic schedule
  (deadline misses counted, no sleep drift) or, in lockstep, once per new telemetry sample (docs/lockstep.md);
- supervisor: vehicle heartbeat (lost after 1.5 s without one and 0.5 s without any message), telemetry
  staleness (hold at 100 ms without ODOMETRY, stop at 500 ms without ODOMETRY or HIGHRES_IMU; refused samples,
  e.g. a sensor fault, do not count as telemetry; without HIGHRES_IMU the estimator flies on ODOMETRY alone),
  Ctrl-C;
- mission: the flight sequence of `offboard.sequencer`, then the shutdown.
Before anything is sent, `warm_up` runs every numba kernel of the flight once (their first call loads or compiles
them). The shutdown is one path for every cause (flight done, Ctrl-C, vehicle or telemetry lost, refusal, controller
failure, the divergence guard of `offboard.guard`, the vehicle leaving OFFBOARD by itself): Land if airborne, wait for
the ground, disarm, then the caller flushes the recording and the socket closes.

Lockstep determinism: a command the sequence sends is placed between two setpoints. The mission waits on a
condition the control loop evaluates after each step; the step that fulfils it closes a gate, and the control
loop does not send the next setpoint until the mission has sent its commands, had them ACKed, and waits again.
"""
from __future__ import annotations

import asyncio
import enum
import gc
import math
import signal
import time
import traceback
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from mavlink_bridge import (CommandDenied, CommandError, CommandSender, EndpointClosed, MavConnection,
                            Partner, Px4Mode, Signer, mavlink, messages)
from mavlink_bridge.px4 import CLIENT_COMPID, CLIENT_SYSID, HEARTBEAT_PERIOD_S
from offboard.controllers.base import Command, Controller, Reference, Trajectory
from offboard.estimator import Estimator
from offboard.guard import LAMBDA_SIGNALS, DivergenceGuard, GuardLimits
from offboard.sequencer import (SETPOINT_OF_PHASE, FlightPlan, Phase, SetpointKind, ShutdownStep, VehicleStatus,
                                shutdown_plan)
from offboard.setpoints import SetpointEncoder, SetpointMode
from offboard.summary import FlightSummary, TrackLog
from offboard.ticker import Ticker
from offboard.trajectories import TrajectoryError, WithTakeoff
from sitl_plant.vehicle.params import VehicleParams

# --- exit codes (docs/offboard-app.md) ---------------------------------------------------------------------------
EXIT_OK = 0               # flown, landed and disarmed
EXIT_ERROR = 1            # internal error, or the controller produced a non-finite command
EXIT_USAGE = 2            # bad command line, file or value, or the port in use (nothing was sent)
EXIT_NO_VEHICLE = 3       # no autopilot heartbeat, no telemetry, or not a multicopter
EXIT_REFUSED = 4          # the vehicle refused or did not answer a step, or did not land / disarm in time
EXIT_LOST = 5             # vehicle lost (no HEARTBEAT for 1.5 s, nothing at all for 0.5 s), or no ODOMETRY for 0.5 s
EXIT_DIVERGED = 6         # the divergence guard (offboard.guard) stopped the flight: landed and disarmed
EXIT_INTERRUPTED = 130    # Ctrl-C (128 + SIGINT): the vehicle was landed and disarmed

# --- timing (what each number protects) --------------------------------------------------------------------------
HEARTBEAT_LOST_S = 1.5          # 1.5 missed PX4 heartbeats (1 Hz, HEARTBEAT.hpp) ...
# ... and nothing else from the vehicle for this long. A lossy link drops heartbeats (at 10 % loss nearly every 40 s
# flight loses at least one, a 2 s gap) while the telemetry behind them says the vehicle is there: a heartbeat gap
# with live telemetry is a warning, counted in the summary.
SILENCE_LOST_S = 0.5
TELEMETRY_STALE_S = 0.1         # hold the last command after this long without ODOMETRY ...
TELEMETRY_LOST_S = 0.5          # ... and stop (Land) after this long without ODOMETRY or HIGHRES_IMU, well inside
                                # PX4's COM_OF_LOSS_T = 1 s (without HIGHRES_IMU alone the estimator's ODOMETRY
                                # fallback flies it until then: no hold)
SUPERVISOR_PERIOD_S = 0.02      # how often those ages are checked
# The longest time one controller update integrates. A gap longer than this between two updates (the process was
# not scheduled: 124 ms measured with four real-time flights on two CPUs) is integrated as one control period, as
# PX4's loops bound their dt (mc_rate_control: dt constrained to 20 ms). Integrated whole, one 124 ms Euler step
# of the RISE integrators commanded 13.5 N m of roll torque at hover and tipped the vehicle 30 deg (once 61 deg,
# which the divergence guard landed).
CONTROL_DT_MAX_S = 0.02
# Attempts per command of the flight sequence (stream rates, OFFBOARD, arm, Land, disarm), 0.5 s each. MAVSDK
# gives up after 3: at 30 % loss each way an attempt fails with probability 1 - 0.7^2 = 0.51, so 3 attempts fail
# 13 % of the time and a flight of four such commands failed before take-off in 4 of 4 runs once (measured,
# tests/test_reliability_link.py's loss-30pct). 10 attempts: 0.12 % per command, 5 s at most on a dead link. The
# commands are idempotent at PX4 (a repeated arm or mode change is ACCEPTED again). Real time only: a lockstep
# link loses nothing (a lost datagram would stall both sides), and there the command timeout is what notices a
# dead plant during a command (no setpoint is unanswered then), so it keeps MAVSDK's 3 x 0.5 s, inside the 2 s in
# which the app must stop after losing the plant (tests/test_reliability_kill.py).
COMMAND_ATTEMPTS = 10
LOCKSTEP_COMMAND_ATTEMPTS = 3
CONNECT_TIMEOUT_S = 10.0        # for the first autopilot HEARTBEAT
# A disarmed vehicle that has sent no telemetry yet may pause much longer without harm: an sitl-plant compiles its
# numba kernels before its first telemetry (15-35 s on a fresh 2-core machine, measured). Once telemetry flows the
# normal limits hold, disarmed or not: a plant killed on the ground is lost within 0.5 s of the app's next
# setpoint, not after 120 s.
GROUND_SILENCE_S = 120.0
TELEMETRY_TIMEOUT_S = GROUND_SILENCE_S   # for ODOMETRY + HIGHRES_IMU after requesting them
KICK_PERIOD_S = 0.1             # idle setpoint while waiting for telemetry (starts a lockstep plant's clock) ...
# ... in lockstep only once the plant's first telemetry set, which it repeats every wall second until the first
# setpoint (docs/lockstep.md 1), has had time to arrive: so every flight starts from simulated time 0.
LOCKSTEP_KICK_AFTER_S = 1.2
STATUS_RATE_HZ = 10.0           # EXTENDED_SYS_STATE (landed state), PX4 onboard default is 5 Hz
# The same vehicle STATUSTEXT is shown and logged at most once per this long: a vehicle answering a flood of bad
# commands repeats one line thousands of times a second, which would make the app slower than its input.
TEXT_REPEAT_S = 1.0
TEXTS_TRACKED = 256             # distinct texts remembered for that (then forgotten all at once)
BASE_MODE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
# Streams of PX4's onboard link (px4-mavlink.md section 5) the app does not use; switched off (interval -1) because
# every message costs both sides a pack or a parse per control step, and lockstep runs them in series.
UNUSED_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  mavlink.MAVLINK_MSG_ID_ALTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
                  mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_TIMESYNC)


class Cause(enum.Enum):
    """Why a flight ended; each maps to one exit code."""

    DONE = EXIT_OK
    ERROR = EXIT_ERROR
    USAGE = EXIT_USAGE             # the app's port could not be bound (in use): nothing was sent
    NO_VEHICLE = EXIT_NO_VEHICLE
    REFUSED = EXIT_REFUSED
    LOST = EXIT_LOST
    DIVERGED = EXIT_DIVERGED
    INTERRUPTED = EXIT_INTERRUPTED


class FlightError(Exception):
    """A flight step failed; `cause` says how, the message is the one-line reason."""

    def __init__(self, cause: Cause, message: str):
        super().__init__(message)
        self.cause = cause


class FlightHook(Protocol):
    """The app's logging hook (offboard.recording.FlightRecorder implements it)."""

    def on_tick(self, t: float, est, ref: Reference, cmd: Command, signals: Callable[[], dict],
                link_stats: Callable[[], dict]) -> None: ...
    def on_event(self, text: str, level: str = "INFO") -> None: ...
    def on_statustext(self, text: str, level: str = "INFO") -> None: ...
    def flush(self) -> None: ...


class NullHook:
    """No logging: what the app uses without a hook (and then skips building `on_tick`'s arguments)."""

    def on_tick(self, *args) -> None:
        pass

    def on_event(self, text: str, level: str = "INFO") -> None:
        pass

    def on_statustext(self, text: str, level: str = "INFO") -> None:
        pass

    def flush(self) -> None:
        pass


@dataclass(frozen=True)
class FlightSetup:
    """Everything a flight needs that can be checked before a socket opens (`offboard.cli` builds it)."""

    endpoint: str                       # "udpin:127.0.0.1:14540" or "udpout:HOST:PORT" (mavlink_bridge.transport)
    nominal: VehicleParams              # the controller's (nominal) parameters
    controller: Controller
    trajectory: Trajectory              # before take-off is prepended
    duration_s: float                   # trajectory phase [s]
    rate_hz: float = 250.0              # control rate (fixed-rate mode) and requested telemetry rate
    mode: SetpointMode = SetpointMode.ACTUATOR
    lockstep: bool = False
    signing_key: bytes | None = None
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    prestream_s: float = 1.0
    guard: GuardLimits = GuardLimits()  # the divergence guard's limits (offboard.guard)


@dataclass
class LoopStats:
    """Timing of the control loop (wall clock)."""

    steps: int = 0
    deadline_misses: int = 0
    stale_steps: int = 0
    long_gaps: int = 0               # controller updates after a gap > CONTROL_DT_MAX_S, integrated as one period
    lateness_s: array = field(default_factory=lambda: array("d"))   # fixed rate: wake-up time minus its slot
    compute_s: array = field(default_factory=lambda: array("d"))    # one step's work
    rtt_s: array = field(default_factory=lambda: array("d"))        # lockstep: setpoint sent -> next sample


@dataclass
class FlightOutcome:
    code: int
    reason: str
    summary: FlightSummary
    loop: LoopStats


@dataclass
class _Waiter:
    """A condition on the control loop's steps that the mission waits for (`_Flight._step_until`)."""

    predicate: Callable[[float], bool]
    future: asyncio.Future


class _Flight:
    """One flight: the tasks of the module docstring around one connection."""

    def __init__(self, setup: FlightSetup, conn: MavConnection, hook: FlightHook | None,
                 report: Callable[[str], None] | None) -> None:
        self.setup = setup
        self.conn = conn
        self.hook = hook or NullHook()
        self.report = report or (lambda text: None)
        self._tick_hook = None if hook is None else hook.on_tick
        self.clock = time.monotonic
        self.status = VehicleStatus()
        self.estimator = Estimator(setup.nominal.gravity_m_s2)
        self.commands = CommandSender(conn.send, own_sysid=CLIENT_SYSID, own_compid=CLIENT_COMPID,
                                      attempts=LOCKSTEP_COMMAND_ATTEMPTS if setup.lockstep else COMMAND_ATTEMPTS)
        self.quick_commands = CommandSender(conn.send, own_sysid=CLIENT_SYSID, own_compid=CLIENT_COMPID, attempts=1)
        self.encoder: SetpointEncoder | None = None
        self.target: tuple[int, int] | None = None
        self.phase = Phase.CONFIGURE
        self.plan: FlightPlan | None = None
        self.reference: Trajectory | None = None
        self.loop_stats = LoopStats()
        self.summary = FlightSummary()
        self.track: TrackLog | None = None
        self._vehicle_seen = asyncio.Event()
        self._telemetry = asyncio.Event()
        self._sample = asyncio.Event()          # lockstep: a complete new sample is waiting for its step
        self._gate = asyncio.Event()            # lockstep: open = the control loop may send the next setpoint
        self._gate.set()
        self._waiter: _Waiter | None = None
        self._pending_usec = -1                 # ODOMETRY time waiting for its HIGHRES_IMU (lockstep)
        self._stepped_usec = -1                 # telemetry time of the last step
        self._t_control0: float | None = None   # flight time at which the controller took over
        self._t_stream0: float | None = None
        self._t_land: float | None = None
        self._last_tx_s = -math.inf             # when the last setpoint went out [s, monotonic]
        self._last_rx_s = -math.inf             # when the last datagram came in
        self._stale = False
        self._cause: Cause | None = None
        self._reason = ""
        self._fly_task: asyncio.Task | None = None
        self._mission_task: asyncio.Task | None = None
        self._heartbeat_usec = -1               # telemetry time when the last HEARTBEAT came (lockstep)
        self._heartbeat_gap = False             # a gap > HEARTBEAT_LOST_S with live telemetry, reported once
        self._interrupts = 0
        self.loops: list[asyncio.Task] = []     # every task of the group but the mission's
        self._inline_steps = False              # lockstep loop running: complete samples step at once
        self._ground_hold = getattr(setup.controller, "set_ground_hold", None)
        self._held: bool | None = None
        torque_applied = getattr(setup.controller, "set_torque_applied", None)
        if torque_applied is not None:     # rates mode: the vehicle's rate loop makes the torque (AdaptiveMrise)
            torque_applied(setup.mode is SetpointMode.ACTUATOR)
        self.guard = DivergenceGuard(setup.guard, LAMBDA_SIGNALS if setup.mode is SetpointMode.ACTUATOR
                                     else ("lambda_hat_1",))
        self._in_offboard = False               # the vehicle reported OFFBOARD and armed since the take-off began
        self._taken_over = False                # ... and then something else: its failsafe or another client
        self._refusing: dict[str, bool] = {}    # message kind -> samples of it are being refused (logged once)
        self._imu_fallback = False              # the estimator flies on ODOMETRY alone (logged on each change)
        self._texts_seen: dict[str, float] = {} # STATUSTEXT -> when it was last shown
        self._held_s = 0.0                      # controller time not integrated: steps held on stale telemetry
        self._tc_updated = 0.0                  # controller time of the last update
        self._hold_gap = False                  # steps were held since that update

    # --- events ----------------------------------------------------------------------------------------------------
    def event(self, text: str, level: str = "INFO") -> None:
        self.report(text)
        self.hook.on_event(text, level)

    def abort(self, cause: Cause, reason: str) -> None:
        """End the flight sequence for `cause` (the first cause wins) and go to the shutdown."""
        if self._cause is not None:
            return
        self._cause, self._reason = cause, reason
        self.event(reason, "WARN")
        if self._fly_task is not None and not self._fly_task.done():
            self._fly_task.cancel()
        elif cause is Cause.LOST and self._waiter is not None and not self._waiter.future.done():
            self._waiter.future.set_exception(FlightError(cause, reason))   # the shutdown waits no longer

    def on_sigint(self) -> None:
        self._interrupts += 1
        if self._fly_task is None:                   # nothing is flying yet: just stop
            self.abort(Cause.INTERRUPTED, "interrupted (Ctrl-C) before the flight")
            if self._mission_task is not None:
                self._mission_task.cancel()
        elif self._interrupts == 1:
            self.abort(Cause.INTERRUPTED, "interrupted (Ctrl-C): landing; Ctrl-C again to stop without landing")
        else:
            self._reason = "interrupted twice: stopped without landing, the vehicle's failsafe is in charge"
            self.event(self._reason, "WARN")
            for task in (*self.loops, self._mission_task):
                task.cancel()

    # --- receive ---------------------------------------------------------------------------------------------------
    async def receive_loop(self) -> None:
        handlers = {mavlink.MAVLink_heartbeat_message: self._on_heartbeat,
                    mavlink.MAVLink_odometry_message: self._on_odometry,
                    mavlink.MAVLink_highres_imu_message: self._on_imu,
                    mavlink.MAVLink_command_ack_message: self._on_ack,
                    mavlink.MAVLink_extended_sys_state_message: self._on_ext_state,
                    mavlink.MAVLink_statustext_message: self._on_statustext}
        conn = self.conn
        while True:
            try:
                items = await conn.recv()
            except EndpointClosed:
                return
            while items is not None:
                now = self._last_rx_s = self.clock()
                for msg in items:
                    handler = handlers.get(type(msg))
                    if handler is not None and self._from_target(msg):
                        handler(msg, now)
                items = conn.recv_nowait()

    def _from_target(self, msg) -> bool:
        if self.target is None:
            return type(msg) is mavlink.MAVLink_heartbeat_message
        return msg.get_srcSystem() == self.target[0] and msg.get_srcComponent() == self.target[1]

    def _on_heartbeat(self, msg, now: float) -> None:
        if self.setup.signing_key is not None and not msg.get_signed():
            return     # on a signed link HEARTBEAT may come unsigned (mavlink_bridge.signing), so anyone could forge
            #            one; armed state and mode are taken from signed ones only (counted: unsigned_accepted)
        if self.target is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return                               # a GCS or companion, not a vehicle
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
        for change in self.status.on_heartbeat(msg, now):
            self.event(change)
        self._heartbeat_usec = self.estimator.odometry_time_usec
        self._vehicle_seen.set()
        self._watch_takeover()

    def _watch_takeover(self) -> None:
        """During the take-off and the trajectory the vehicle flies in OFFBOARD, armed. Once it has said so, a
        heartbeat saying otherwise means its failsafe or another client took over: the flight ends (exit 4) and
        the shutdown follows the vehicle (waits for its landing, or lands it) instead of "tracking" on. (A PX4
        reports a mode change with its next 1 Hz heartbeat, so until OFFBOARD has been seen nothing is inferred.)"""
        if self.phase not in (Phase.TAKEOFF, Phase.TRACK) or self._cause is not None:
            return
        st = self.status
        if st.armed and st.mode is Px4Mode.OFFBOARD:
            self._in_offboard = True
        elif self._in_offboard:
            self._taken_over = True
            what = ("disarmed" if not st.armed else
                    f"left OFFBOARD for {st.mode.label if st.mode else f'custom mode {st.custom_mode:#x}'}")
            self.abort(Cause.REFUSED, f"the vehicle {what} during the {self.phase.value}: its failsafe or another "
                                      f"client took over")

    def _on_odometry(self, msg, now: float) -> None:
        est = self.estimator
        faults = est.stats.faults
        if not est.on_odometry(msg, now):
            self._refusal("ODOMETRY", est.stats.faults > faults)
            return
        self._refusal("ODOMETRY", False)
        if est.imu_fallback is not self._imu_fallback:
            self._imu_fallback = est.imu_fallback
            self.event("no usable HIGHRES_IMU: angular acceleration and acceleration from ODOMETRY"
                       if est.imu_fallback else "HIGHRES_IMU in use again", "WARN" if est.imu_fallback else "INFO")
        if self._last_tx_s > -math.inf and self.setup.lockstep:
            self.loop_stats.rtt_s.append(now - self._last_tx_s)
        if self._pending_usec >= 0 or est.imu_time_usec >= msg.time_usec:
            self._sample_ready()                     # complete, or a newer sample supersedes the waiting one
        else:
            self._pending_usec = msg.time_usec       # wait for its HIGHRES_IMU

    def _on_imu(self, msg, now: float) -> None:
        est = self.estimator
        faults = est.stats.faults
        accepted = est.on_highres_imu(msg, now)
        self._refusal("HIGHRES_IMU", not accepted and est.stats.faults > faults)
        if accepted and 0 <= self._pending_usec <= msg.time_usec:
            self._sample_ready()

    def _refusal(self, kind: str, refused: bool) -> None:
        """Log the first sample of `kind` refused for what it said (non-finite, frozen, out of range: a sensor
        fault), and the first valid one after; refused samples never reach the controller, and do not count as
        telemetry, so a long run of them is a telemetry loss (the supervisor)."""
        if refused and not self._refusing.get(kind):
            self._refusing[kind] = True
            then = "flying on ODOMETRY" if kind == "HIGHRES_IMU" else "flying on the last valid sample"
            self.event(f"telemetry refused: {self.estimator.last_refusal}; {then}", "WARN")
        elif not refused and self._refusing.get(kind):
            self._refusing[kind] = False
            self.event(f"{kind} valid again ({self.estimator.stats.faults} samples refused so far)")

    def _sample_ready(self) -> None:
        self._pending_usec = -1
        if not self.estimator.ready:
            return
        self._telemetry.set()
        if self._inline_steps and self._gate.is_set():
            self._lockstep_step()      # in the receive path: no task switch between a sample and its setpoint
        else:
            self._sample.set()

    def _on_ack(self, msg, now: float) -> None:
        if not self.commands.deliver(msg):
            self.quick_commands.deliver(msg)

    def _on_ext_state(self, msg, now: float) -> None:
        self.status.on_extended_sys_state(msg)

    def _on_statustext(self, msg, now: float) -> None:
        text = self.status.on_statustext(msg)
        if now - self._texts_seen.get(text, -math.inf) < TEXT_REPEAT_S:
            self.summary.texts_repeated += 1
            return
        if len(self._texts_seen) >= TEXTS_TRACKED:
            self._texts_seen.clear()
        self._texts_seen[text] = now
        level = "WARN" if msg.severity <= mavlink.MAV_SEVERITY_WARNING else "INFO"
        self.hook.on_statustext(text, level)
        self.event(f"vehicle: {text}", level)

    # --- heartbeat and supervisor ------------------------------------------------------------------------------------
    async def heartbeat_loop(self) -> None:
        beat = messages.heartbeat(mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        while True:
            self.conn.send(beat)
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

    def telemetry_age_s(self, now: float) -> float:
        """Wall time without a valid ODOMETRY, or (fixed rate) HIGHRES_IMU, whichever is older. In lockstep the
        plant only answers setpoints, so the age counts from the last setpoint still unanswered (a pause for a
        command is not a telemetry loss)."""
        est = self.estimator
        if self.setup.lockstep:
            return now - self._last_tx_s if self._last_tx_s > est.odometry_rx_s else 0.0
        return now - min(est.odometry_rx_s, est.imu_rx_s)

    def hold_age_s(self, now: float) -> float:
        """The telemetry age after which the last command is held: ODOMETRY's alone in real time (the estimator
        flies on ODOMETRY without HIGHRES_IMU), `telemetry_age_s` in lockstep."""
        if self.setup.lockstep:
            return self.telemetry_age_s(now)
        return now - self.estimator.odometry_rx_s

    def _missing(self, hold: bool = False) -> str:
        """What the telemetry age (`hold`: the hold age) is about: "ODOMETRY", "HIGHRES_IMU", with the refusals
        if there are any."""
        est = self.estimator
        kind = "ODOMETRY" if self.setup.lockstep or hold or est.odometry_rx_s <= est.imu_rx_s else "HIGHRES_IMU"
        return kind if not self._refusing.get(kind) else f"valid {kind} ({est.last_refusal})"

    def patient(self, armed: bool) -> bool:
        """Disarmed, and no telemetry yet (GROUND_SILENCE_S)."""
        return not armed and self.estimator.odometry_time_usec < 0

    def heartbeat_age_s(self, now: float) -> float:
        """Time without the vehicle's HEARTBEAT. In lockstep the plant sends it at 1 Hz of simulated time, so its
        age is counted in telemetry time (a slow lockstep is not a lost vehicle; a dead one stops the telemetry,
        which the telemetry age catches)."""
        if self.setup.lockstep and self._heartbeat_usec >= 0:
            return (self.estimator.odometry_time_usec - self._heartbeat_usec) * 1e-6
        return self.status.heartbeat_age_s(now)

    def silence_s(self, now: float) -> float:
        """Wall time without any datagram from the vehicle (lockstep: since the last setpoint still unanswered)."""
        if self.setup.lockstep:
            return now - self._last_tx_s if self._last_tx_s > self._last_rx_s else 0.0
        return now - self._last_rx_s

    def check_heartbeat(self, now: float, armed: bool) -> None:
        """Lost: no HEARTBEAT for HEARTBEAT_LOST_S and nothing at all for SILENCE_LOST_S (while disarmed on the
        ground: GROUND_SILENCE_S each). A heartbeat gap while other messages still arrive is a link problem:
        warned about and counted, once per gap."""
        hb_age = self.heartbeat_age_s(now)
        silence = self.silence_s(now)
        patient = self.patient(armed)
        if hb_age > (GROUND_SILENCE_S if patient else HEARTBEAT_LOST_S) and \
                silence > (GROUND_SILENCE_S if patient else SILENCE_LOST_S):
            self.abort(Cause.LOST, f"vehicle lost: no HEARTBEAT for {hb_age:.1f} s, no message for {silence:.2f} s")
        elif hb_age > HEARTBEAT_LOST_S and silence <= SILENCE_LOST_S and not self._heartbeat_gap:
            self._heartbeat_gap = True
            self.summary.heartbeat_gaps += 1
            self.event(f"no HEARTBEAT for {hb_age:.1f} s, but telemetry still arrives: heartbeats lost on the link",
                       "WARN")
        elif hb_age <= HEARTBEAT_LOST_S:
            self._heartbeat_gap = False

    async def supervise(self) -> None:
        while True:
            await asyncio.sleep(SUPERVISOR_PERIOD_S)
            now = self.clock()
            armed = self.status.armed
            self.check_heartbeat(now, armed)
            age = self.telemetry_age_s(now)
            if age > (GROUND_SILENCE_S if self.patient(armed) else TELEMETRY_LOST_S):
                self.abort(Cause.LOST, f"telemetry lost: no {self._missing()} for {age:.2f} s")
            age = self.hold_age_s(now)
            if age > TELEMETRY_STALE_S and not self._stale:
                self._stale = True
                held = ("the last thrust, zero torques" if self.setup.mode is SetpointMode.ACTUATOR
                        else "the last setpoint")
                self.event(f"telemetry stale: no {self._missing(hold=True)} for {age * 1e3:.0f} ms, holding {held}"
                           if armed else f"no ODOMETRY for {age * 1e3:.0f} ms: waiting for the vehicle (disarmed)",
                           "WARN")
            elif age <= TELEMETRY_STALE_S and self._stale:
                self._stale = False
                self.event("telemetry back")

    # --- control -----------------------------------------------------------------------------------------------------
    async def lockstep_loop(self) -> None:
        """One step per new telemetry sample, each answered by one setpoint (docs/lockstep.md 4). While the gate is
        open the receive path runs the step as soon as the sample is complete; this task runs the steps of samples
        that arrived while it was closed, once it opens."""
        self._inline_steps = True
        while True:
            await self._sample.wait()
            self._sample.clear()
            if not self._gate.is_set():
                await self._gate.wait()
            self._lockstep_step()

    def _lockstep_step(self) -> None:
        usec = self.estimator.odometry_time_usec
        if usec > self._stepped_usec:
            self._stepped_usec = usec
            self.step(usec * 1e-6, usec)

    async def fixed_rate_loop(self) -> None:
        """Steps at `rate_hz` on a monotonic schedule (offboard.ticker: slot k at t0 + k / rate, never re-based on a
        late wake-up); a wake-up after more than one slot has expired skips the missed ones and counts them."""
        stats, clock = self.loop_stats, self.clock
        ticker = Ticker(1.0 / self.setup.rate_hz)
        try:
            while True:
                expired = await ticker.wait()
                now = clock()
                stats.deadline_misses += expired - 1
                stats.lateness_s.append(now - ticker.slot_time(ticker.k))
                self.step(now - ticker.t0, max(self.estimator.odometry_time_usec, 0))
                stats.compute_s.append(clock() - now)
        finally:
            ticker.close()

    def step(self, t: float, time_usec: int) -> None:
        """One control step at flight time t [s]: the phase's setpoint, echoing telemetry time `time_usec`."""
        if self._t_stream0 is None:
            self._t_stream0 = t
        kind = SETPOINT_OF_PHASE[self.phase]
        if kind is SetpointKind.CONTROL:
            self._control(t, time_usec)
        elif kind is SetpointKind.IDLE:
            self._send(self.encoder.idle(time_usec))
        elif kind is SetpointKind.HOLD:
            self._hold(time_usec)
        self.loop_stats.steps += 1
        waiter = self._waiter
        if waiter is not None and not waiter.future.done() and waiter.predicate(t):
            if self.setup.lockstep:
                self._gate.clear()
            waiter.future.set_result(t)

    def _control(self, t: float, time_usec: int) -> None:
        est = self.estimator.estimate
        if self._t_control0 is None:
            self._t_control0 = t
            self.controller.reset(1, 0.0, est, self.reference.sample(0.0))
            self.guard.reset()
        on_ground = self.status.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        if self._ground_hold is not None and on_ground != self._held:
            self._held = on_ground                      # integrators held while resting (AdaptiveMrise)
            self._ground_hold(np.array([on_ground]))
        tc = t - self._t_control0
        phase = self.plan.phase_after_arming(tc)
        if phase is not self.phase and phase is not Phase.DONE:
            self.phase = phase
            self.event(f"{phase.value}: t = {tc:.2f} s")
        if self._stale and not self.setup.lockstep:
            self.loop_stats.stale_steps += 1
            self._hold_gap = True
            self._send(self.encoder.hold(time_usec))
            return
        ref = self.reference.sample(tc)
        diverged = self.guard.check(tc, est, ref, self.controller.signals)
        if diverged is not None:
            self.abort(Cause.DIVERGED, diverged)        # the shutdown lands; until then the last command holds
            self._hold(time_usec)
            return
        try:
            cmd = self.controller.update(self._controller_time(tc), est, ref)
            msg = self.encoder.command(cmd, time_usec)
        except (ValueError, ArithmeticError) as exc:    # NonFiniteCommand is a ValueError
            self.abort(Cause.ERROR, f"controller {self.controller.name} failed at t = {tc:.3f} s: {exc}")
            self._hold(time_usec)
            return
        self._send(msg)
        self.track.record(tc, est, ref, cmd)
        if self._tick_hook is not None:
            # callables: a hook that logs at a lower rate builds them only for the steps it keeps
            self._tick_hook(time_usec * 1e-6, est, ref, cmd, self.controller.signals, self.link_stats)

    def _controller_time(self, tc: float) -> float:
        """The controller's clock: controller time less the time held on stale telemetry and the excess of every gap
        longer than CONTROL_DT_MAX_S (the process was not scheduled). The controllers integrate over t - t_previous;
        across a hold or a stall that would be one step of hundreds of ms on errors nobody observed (it made
        lambda-hat jump 900x after a 300 ms sensor fault, and 13.5 N m of torque after a 124 ms stall, measured),
        so such a gap counts as one control period, as PX4's loops bound their dt (mc_rate_control: dt constrained
        to 20 ms). The reference keeps real time."""
        gap = tc - self._tc_updated
        if self._hold_gap or gap > CONTROL_DT_MAX_S:
            self.loop_stats.long_gaps += not self._hold_gap
            self._held_s += max(0.0, gap - 1.0 / self.setup.rate_hz)
            self._hold_gap = False
        self._tc_updated = tc
        return tc - self._held_s

    def _hold(self, time_usec: int) -> None:
        """Send the last command again, re-stamped (the hook sees only steps in which the controller ran)."""
        self._send(self.encoder.repeat(time_usec))

    def _send(self, msg) -> None:
        self.conn.send(msg)
        self._last_tx_s = self.clock()

    @property
    def controller(self) -> Controller:
        return self.setup.controller

    def link_stats(self) -> dict[str, float]:
        s, ls = self.conn.link.stats, self.loop_stats
        return {"messages_received": s.messages_received, "messages_sent": s.messages_sent, "lost": s.lost,
                "signature_failures": s.signing_refusals,
                "latency_s": ls.rtt_s[-1] if ls.rtt_s else math.nan,
                "loop_compute_s": ls.compute_s[-1] if ls.compute_s else math.nan,
                "deadline_misses": ls.deadline_misses}

    # --- mission -----------------------------------------------------------------------------------------------------
    async def _step_until(self, predicate: Callable[[float], bool], timeout_s: float | None = None) -> bool:
        """Let the control loop run until a step satisfies `predicate(t)`; False on a wall-clock timeout."""
        waiter = _Waiter(predicate, asyncio.get_running_loop().create_future())
        self._waiter = waiter
        self._gate.set()
        try:
            async with asyncio.timeout(timeout_s):
                await waiter.future
            return True
        except TimeoutError:
            return False
        finally:
            self._waiter = None

    async def command(self, command: int, params: list[float], what: str, *, quick: bool = False) -> None:
        """Send a command and wait for ACCEPTED; FlightError(REFUSED) quoting the vehicle's last STATUSTEXT."""
        if self.setup.lockstep:
            self._gate.clear()                      # between two setpoints (docs/lockstep.md 5)
        sender = self.quick_commands if quick else self.commands
        try:
            await sender.send_command(command, params, target_system=self.target[0],
                                      target_component=self.target[1])
        except CommandError as exc:
            code = f" = {exc.result}" if isinstance(exc, CommandDenied) else ""
            said = f" (vehicle: {self.status.texts[-1]})" if self.status.texts else ""
            raise FlightError(Cause.REFUSED, f"{what} failed: {exc}{code}{said}") from None

    async def connect(self) -> None:
        timeout = self.setup.connect_timeout_s
        try:
            async with asyncio.timeout(timeout):
                await self._vehicle_seen.wait()
        except TimeoutError:
            raise FlightError(Cause.NO_VEHICLE, (
                f"no vehicle on {self.setup.endpoint}: no HEARTBEAT from an autopilot within {timeout:g} s "
                f"(expected PX4 or `sitl-plant` sending to this port)")) from None
        if not self.status.is_multicopter:
            kind = mavlink.enums["MAV_TYPE"].get(self.status.mav_type)
            name = kind.name if kind is not None else f"MAV_TYPE {self.status.mav_type}"
            raise FlightError(Cause.NO_VEHICLE, f"vehicle {self.target[0]}/{self.target[1]} is {name}, not a "
                                                f"multicopter: refusing to fly it")
        self.encoder = SetpointEncoder(self.setup.mode, self.setup.nominal, target_system=self.target[0],
                                       target_component=self.target[1])
        self.event(f"vehicle {self.target[0]}/{self.target[1]} on {self.setup.endpoint}")

    async def configure(self) -> None:
        """Telemetry at the control rate, then wait for the first complete sample (kicking a lockstep plant)."""
        interval_us = 1e6 / self.setup.rate_hz
        for msg_id, name in ((mavlink.MAVLINK_MSG_ID_ODOMETRY, "ODOMETRY"),
                             (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, "HIGHRES_IMU")):
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us],
                               f"requesting {name} at {self.setup.rate_hz:g} Hz")
        try:
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                               [mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6 / STATUS_RATE_HZ],
                               "requesting EXTENDED_SYS_STATE")
        except FlightError as exc:
            self.event(f"{exc}; landing is detected from the disarm instead", "WARN")
        for msg_id in UNUSED_STREAMS:
            try:
                await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, -1], "")
            except FlightError:
                pass                                  # a stream this vehicle does not have: nothing to stop
        start = self.clock()
        kick_from = start + (LOCKSTEP_KICK_AFTER_S if self.setup.lockstep else 0.0)
        while not self._telemetry.is_set():
            if self.clock() > start + TELEMETRY_TIMEOUT_S:
                raise FlightError(Cause.NO_VEHICLE, f"no telemetry: ODOMETRY and HIGHRES_IMU not received within "
                                                    f"{TELEMETRY_TIMEOUT_S:g} s of requesting them")
            if self.clock() >= kick_from:
                self._send(self.encoder.idle(max(self.estimator.odometry_time_usec, 0)))
            try:
                async with asyncio.timeout(KICK_PERIOD_S):
                    await self._telemetry.wait()
            except TimeoutError:
                pass

    def prepare_reference(self) -> None:
        """Take-off from where the vehicle stands onto the trajectory, then the trajectory (WithTakeoff)."""
        est = self.estimator.estimate
        q = est.q_enu_flu[0]
        yaw = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))
        try:
            self.reference = WithTakeoff(self.setup.trajectory, start_position_enu=tuple(est.p_enu[0]),
                                         start_yaw=yaw)
        except TrajectoryError as exc:
            raise FlightError(Cause.ERROR, f"take-off from {np.round(est.p_enu[0], 2)} m: {exc}") from None
        self.plan = FlightPlan(takeoff_s=self.reference.takeoff_duration_s, track_s=self.setup.duration_s,
                               prestream_s=self.setup.prestream_s)
        self.track = TrackLog([(self.plan.takeoff_s, self.plan.controlled_s)], 1.0 / self.setup.rate_hz)

    async def fly(self) -> None:
        """Stream, OFFBOARD, arm, take off, fly the trajectory (the sequencer's table)."""
        self.phase = Phase.PRESTREAM
        await self._step_until(lambda t: t >= self._t_stream0 + self.plan.prestream_s)
        self.phase = Phase.OFFBOARD
        await self.command(mavlink.MAV_CMD_DO_SET_MODE, [BASE_MODE_CUSTOM, Px4Mode.OFFBOARD.main, 0],
                           "switching to OFFBOARD")
        self.phase = Phase.ARM
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], "arming")
        self.phase = Phase.TAKEOFF
        self.event(f"take-off: {self.plan.takeoff_s:.2f} s onto {self.setup.trajectory.name}")
        await self._step_until(lambda t: self._t_control0 is not None
                               and t - self._t_control0 >= self.plan.controlled_s)
        self.event("trajectory done")

    async def shutdown(self, cause: Cause) -> str:
        """Land if airborne, wait for the ground, disarm: one path for every cause. Returns a problem or ''."""
        lost = cause is Cause.LOST
        silent = self.clock() - self._last_rx_s > TELEMETRY_LOST_S
        for step in shutdown_plan(self.status):
            if step is ShutdownStep.LAND and lost and silent:
                return "the vehicle is silent: its own failsafe is in charge"   # nothing would reach it
            if step is ShutdownStep.LAND:
                problem = await self._land(quick=lost)
                if problem:
                    return problem
            elif step is ShutdownStep.WAIT_LANDED and not lost:
                if self._t_land is None:          # landing already (its failsafe, another client): no Land sent
                    self.phase, self._t_land = Phase.LAND, self._flight_time()
                    self.event("following the vehicle's own landing")
                try:
                    landed = await self._step_until(lambda t: self.status.on_ground, self.plan.land_timeout_s)
                except FlightError:
                    return "the landing could not be followed: the vehicle's own failsafe is in charge"
                if not landed:
                    return f"not landed {self.plan.land_timeout_s:g} s after the Land command"
                self.summary.landing_s = self._flight_time() - self._t_land
            elif step is ShutdownStep.DISARM and self.status.armed and not lost:
                self.phase = Phase.DISARM
                try:
                    await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0], "disarming")
                    self.event("disarm accepted")
                except FlightError as exc:
                    if self.status.armed:
                        return str(exc)
        return ""

    async def _land(self, quick: bool) -> str:
        self.phase = Phase.LAND
        self._t_land = self._flight_time()
        self.event("landing (AUTO.LAND)")
        try:
            await self.command(mavlink.MAV_CMD_DO_SET_MODE,
                               [BASE_MODE_CUSTOM, Px4Mode.AUTO_LAND.main, Px4Mode.AUTO_LAND.sub],
                               "switching to AUTO.LAND", quick=quick)
            return ""
        except FlightError as first:
            if quick:
                return f"{first}; the vehicle's own failsafe is in charge"
            self.event(f"{first}; trying NAV_LAND", "WARN")
        try:
            await self.command(mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan],
                               "NAV_LAND")
            return ""
        except FlightError as exc:
            return str(exc)

    def emergency_land(self) -> None:
        """After an internal error stopped the loops: one unacknowledged Land command if the vehicle is armed."""
        if self.status.armed and self.target is not None:
            self.conn.send(messages.command_long(
                mavlink.MAV_CMD_DO_SET_MODE, [BASE_MODE_CUSTOM, Px4Mode.AUTO_LAND.main, Px4Mode.AUTO_LAND.sub],
                target_system=self.target[0], target_component=self.target[1]))

    def _flight_time(self) -> float:
        usec = self.estimator.odometry_time_usec
        return usec * 1e-6 if self.setup.lockstep else self.clock()

    async def mission(self, tg: asyncio.TaskGroup) -> None:
        """Connect, configure, fly, shut down; then stop the other loops so the group can end."""
        self._mission_task = asyncio.current_task()
        try:
            if self._cause is not None:                # Ctrl-C during the warm-up: nothing was sent yet
                return
            await self.connect()
            await self.configure()
            self.prepare_reference()
            # What exists now (modules, numba dispatchers, numpy) lives for the whole flight: keep it out of the
            # collector's generations, so a full collection during the flight scans only the flight's own objects.
            gc.collect()
            gc.freeze()
            self.loops.append(tg.create_task(self.lockstep_loop() if self.setup.lockstep
                                             else self.fixed_rate_loop()))
            self.loops.append(tg.create_task(self.supervise()))
            await self._fly_then_shutdown()
        finally:
            gc.unfreeze()
            for task in self.loops:
                task.cancel()

    async def _fly_then_shutdown(self) -> None:
        self._fly_task = asyncio.ensure_future(self.fly())
        try:
            await self._fly_task
        except asyncio.CancelledError:
            if asyncio.current_task().cancelling():
                raise                                 # the mission itself is cancelled (second Ctrl-C)
        except FlightError as exc:
            self.abort(exc.cause, str(exc))
        cause = self._cause or Cause.DONE
        problem = await self.shutdown(cause)
        if cause is Cause.DONE and self._cause is not None:
            cause = self._cause                       # lost during the landing: that is the cause
        self.phase = Phase.DONE
        self._gate.set()
        self.hook.flush()
        if problem:
            self.event(problem, "WARN")
            if cause is Cause.DONE:
                self._cause, self._reason = Cause.REFUSED, problem
            else:
                self._reason = f"{self._reason}; {problem}"
        elif cause is Cause.INTERRUPTED and self._interrupts == 1:
            self._reason = "interrupted (Ctrl-C): landed and disarmed"
        elif cause is Cause.DIVERGED or self._taken_over:
            self._reason = f"{self._reason}; landed and disarmed"

    def finish_summary(self, wall_s: float) -> FlightSummary:
        s, plan, ls = self.summary, self.plan, self.conn.link.stats
        if plan is not None and self.track.k:
            s.controlled_s = self.track.last_t
            s.takeoff_s = min(plan.takeoff_s, s.controlled_s)
            s.tracked_s = max(0.0, min(s.controlled_s - plan.takeoff_s, plan.track_s))
            s.tracking = self.track.metrics()
            s.diverged_at_s = self.track.diverged_at_s
        s.control_steps = self.loop_stats.steps
        s.deadline_misses, s.stale_steps = self.loop_stats.deadline_misses, self.loop_stats.stale_steps
        s.long_gaps = self.loop_stats.long_gaps
        s.messages_received, s.messages_sent, s.messages_lost = ls.messages_received, ls.messages_sent, ls.lost
        s.link_errors, s.wall_s = ls.errors, wall_s
        s.datagrams_received = ls.datagrams_in
        s.refused = self.estimator.stats.faults_by_reason()
        return s


def warm_up(setup: FlightSetup) -> None:
    """Run every per-step call of a flight once on throw-away inputs: estimator (both ODOMETRY velocity frames, the
    gyro derivative), controller (ground hold on and off), signals, setpoint encoder, tracking metrics. The first
    call of a numba kernel loads it from its cache (0.2 s for the adaptive MRISE) or, on a fresh machine, compiles
    it (seconds); in the first control step that would stall a lockstep plant past its timeout (docs/lockstep.md
    6). The controller is reset when it takes over, so nothing of this reaches the flight."""
    dt, g = 1.0 / setup.rate_hz, setup.nominal.gravity_m_s2
    estimator = Estimator(g)
    for k, child in ((1, mavlink.MAV_FRAME_LOCAL_NED), (2, mavlink.MAV_FRAME_BODY_FRD)):
        usec = round(k * dt * 1e6)
        estimator.on_highres_imu(messages.highres_imu(time_usec=usec, acc_frd=(0.0, 0.0, -g),
                                                      gyro_frd=(0.0, 0.0, 0.0)), 0.0)
        estimator.on_odometry(messages.odometry(time_usec=usec, position_ned=(0.0, 0.0, 0.0),
                                                q_ned_frd=(1.0, 0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
                                                rates_frd=(0.0, 0.0, 0.0), child_frame_id=child), 0.0)
    est, ref = estimator.estimate, setup.trajectory.sample(0.0)
    controller, hold = setup.controller, getattr(setup.controller, "set_ground_hold", None)
    controller.reset(1, 0.0, est, ref)
    track = TrackLog([(0.0, 1.0)], dt)
    encoder = SetpointEncoder(setup.mode, setup.nominal)
    for k, on_ground in ((1, True), (2, False)):
        if hold is not None:
            hold(np.array([on_ground]))
        cmd = controller.update(k * dt, est, ref)
        track.record(k * dt, est, ref, cmd)
        encoder.command(cmd, k)
    controller.signals()
    encoder.repeat(3)
    encoder.idle(4)


async def _run_tasks(flight: _Flight) -> None:
    async with asyncio.TaskGroup() as tg:
        flight.loops += [tg.create_task(flight.receive_loop()), tg.create_task(flight.heartbeat_loop())]
        tg.create_task(flight.mission(tg))


def _internal_error(exc: BaseException) -> str:
    where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    at = f" at {Path(where.filename).name}:{where.lineno}" if where else ""
    return f"internal error{at}: {type(exc).__name__}: {exc}"


async def open_connection(setup: FlightSetup) -> MavConnection:
    """The app's end of the link (OSError, e.g. AddressInUseError, with a one-line message)."""
    signer = Signer(setup.signing_key) if setup.signing_key is not None else None
    return await MavConnection.open(setup.endpoint, sysid=CLIENT_SYSID, compid=CLIENT_COMPID,
                                    partner=Partner.FIRST, signer=signer)


async def fly(setup: FlightSetup, hook: FlightHook | None = None, report: Callable[[str], None] | None = None,
              conn: MavConnection | None = None) -> FlightOutcome:
    """Fly `setup` once; never raises for a flight problem: the outcome has the exit code and the reason.

    `hook` gets every control step and event (the recording), `report` every event line (the console); `conn`
    is an already open connection (from `open_connection`), which this closes. `warm_up(setup)` runs first,
    before anything is sent.
    """
    t_wall = time.monotonic()
    if conn is None:
        try:
            conn = await open_connection(setup)
        except OSError as exc:
            return FlightOutcome(EXIT_USAGE, str(exc.strerror or exc), FlightSummary(), LoopStats())
    flight = _Flight(setup, conn, hook, report)
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, flight.on_sigint)
    try:
        warm_up(setup)
        await _run_tasks(flight)
    except* FlightError as group:
        exc = group.exceptions[0]
        flight._cause, flight._reason = exc.cause, str(exc)
    except* Exception as group:                      # a bug: one line saying where, and a best-effort Land
        flight._cause, flight._reason = Cause.ERROR, _internal_error(group.exceptions[0])
        flight.emergency_land()
    finally:
        loop.remove_signal_handler(signal.SIGINT)
        conn.close()
    summary = flight.finish_summary(time.monotonic() - t_wall)
    cause = flight._cause or Cause.DONE
    reason = flight._reason or ("flight complete: landed and disarmed" if cause is Cause.DONE else cause.name)
    return FlightOutcome(cause.value, reason, summary, flight.loop_stats)
