"""The offboard app: fly a controller over MAVLink against PX4 or `sitl-plant` (issue 6; docs/offboard-app.md).

What stays here is the connection, the flight sequence, the lockstep gate and the receive dispatch; everything they
apply lives in a room of its own, most without I/O (docs/architecture.md, "The app's rooms"). One asyncio
`TaskGroup` holds the concurrent loops, each with one job:
- receive: datagrams -> messages -> the telemetry intake (`offboard.flight.core.intake`), vehicle status, command ACKs;
- heartbeat: our HEARTBEAT at 1 Hz of wall time (px4-mavlink.md section 1: a GCS-type client);
- control: one `offboard.flight.core.control_step.ControlStep` and one setpoint per step, either at a fixed rate on a monotonic
  schedule (`offboard.flight.realtime_loop`) or, in lockstep, once per complete telemetry sample (docs/lockstep.md);
- link watch: the rules of `offboard.flight.core.supervisor` every 20 ms on what the app observed (`offboard.flight.link_watch`);
- mission: the flight sequence of `offboard.flight.core.sequencer`, then the shutdown (`offboard.flight.shutdown`: one path for
  every cause), after which the caller flushes the recording and the socket closes.
Before anything is sent, `warm_up` runs every numba kernel of the flight once.

Lockstep determinism: a command the sequence sends is placed between two setpoints. The mission waits on a
condition the control loop evaluates after each step; the step that fulfils it closes a gate, and the control
loop does not send the next setpoint until the mission has sent its commands, had them ACKed, and waits again.
"""
from __future__ import annotations

import asyncio
import gc
import math
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mavlink_bridge import EndpointClosed, MavConnection, Partner, Px4Mode, Signer, mavlink, messages
from mavlink_bridge.px4 import CLIENT_COMPID, CLIENT_SYSID, HEARTBEAT_PERIOD_S
from mavlink_bridge.signing import FRESHNESS_REALTIME_S
from offboard.flight.core.control_step import ControlStep, StepResult
from offboard.flight.core.ending import Ending, internal_error
from offboard.flight.core.estimator import Estimator
from offboard.flight.core.flight_types import (EXIT_USAGE, Cause, FlightError, FlightHook, FlightOutcome, FlightSetup,
                                               LoopStats, NullHook)
from offboard.flight.core.intake import Sample, TelemetryIntake
from offboard.flight.core.link_stats import link_stats
from offboard.flight.core.outcome import OutcomeJudge
from offboard.flight.core.sequencer import (SETPOINT_OF_PHASE, FlightPlan, Phase, SetpointKind, VehicleStatus,
                                            start_refusal, type_refusal)
from offboard.flight.core.setpoints import SetpointMode
from offboard.flight.core.summary import FlightSummary, finish_summary
from offboard.flight.core.supervisor import TELEMETRY_LOST_S, LinkSupervisor
from offboard.flight.core.takeoff import prepare_reference
from offboard.flight.core.texts import TextFilter
from offboard.flight.link_setup import request_telemetry, wait_for_telemetry, wait_for_vehicle
from offboard.flight.link_watch import LinkTimes, LinkWatch
from offboard.flight.realtime_loop import fixed_rate_loop
from offboard.flight.shutdown import BASE_MODE_CUSTOM, Shutdown, emergency_land
from offboard.flight.vehicle_commands import VehicleCommands
from offboard.flight.warm_up import kernel_modules, warm_up
from sitl_plant.vehicle import jit

MAVLINK_IFLAG_SIGNED = 0x01           # MAVLink 2 incompat_flags: the frame carries a signature

INTERRUPTS = ((signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM"), (signal.SIGHUP, "SIGHUP"))


@dataclass
class _Waiter:
    """A condition on the control loop's steps that the mission waits for (`_Flight.step_until`)."""

    predicate: Callable[[float], bool]
    future: asyncio.Future


class _Flight:
    """One flight: the tasks of the module docstring around one connection; the shutdown's `FlightPort`."""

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
        self.intake = TelemetryIntake(self.estimator, self.event)
        self.texts = TextFilter()
        self.ending = Ending()
        self.commands = VehicleCommands(conn.send, setup.lockstep, self.status)
        held = "the last thrust, zero torques" if setup.mode is SetpointMode.ACTUATOR else "the last setpoint"
        self.supervisor = LinkSupervisor(setup.lockstep, held)
        self.times = LinkTimes()                # stamped here, read by the link watch and the shutdown
        self.watch = LinkWatch(self.supervisor, self.times, self.status, self.intake, self.abort, self.event,
                               self.clock)
        self.shutdown = Shutdown(self)
        self.control: ControlStep | None = None   # once the vehicle is known (its ids address the setpoints)
        self.target: tuple[int, int] | None = None
        self.phase = Phase.CONFIGURE
        self.plan: FlightPlan | None = None
        self.judge: OutcomeJudge | None = None   # once the start position (the ground) is known
        self.loop_stats = LoopStats()
        self._link_stats = lambda: link_stats(conn.link.stats, self.loop_stats)   # read only for logged steps
        self.summary = FlightSummary()
        self._vehicle_seen = asyncio.Event()
        self._telemetry = asyncio.Event()
        self._sample = asyncio.Event()          # lockstep: a complete new sample is waiting for its step
        self._gate = asyncio.Event()            # lockstep: open = the control loop may send the next setpoint
        self._gate.set()
        self._waiter: _Waiter | None = None
        self._stepped_usec = -1                 # telemetry time of the last step
        self._t_stream0: float | None = None
        self._fly_task: asyncio.Task | None = None
        self._mission_task: asyncio.Task | None = None
        self._interrupts = 0
        self._stopping = False                  # an interrupt cancelled the mission: the group ends
        self._signal = "Ctrl-C"                 # the interrupting signal, for the lines
        self._inline_steps = False              # lockstep loop running: complete samples step at once

    # --- events ----------------------------------------------------------------------------------------------------
    def event(self, text: str, level: str = "INFO") -> None:
        self.report(text)
        self.hook.on_event(text, level, self.vehicle_time())

    def vehicle_time(self) -> float | None:
        """The vehicle's clock [s] as its last telemetry sample gave it (what the recording's timeline is), None
        before the first: a text stamped with it lands where it happened, also outside the control steps."""
        usec = self.estimator.odometry_time_usec
        return usec * 1e-6 if usec >= 0 else None

    def abort(self, cause: Cause, reason: str) -> None:
        """End the flight sequence for `cause` (the first cause wins) and go to the shutdown."""
        if not self.ending.first(cause, reason):
            return
        self.event(reason, "WARN")
        if self._fly_task is not None and not self._fly_task.done():
            self._fly_task.cancel()
        elif cause is Cause.LOST and self._waiter is not None and not self._waiter.future.done():
            self._waiter.future.set_exception(FlightError(cause, reason))   # the shutdown waits no longer

    def on_signal(self, name: str = "Ctrl-C") -> None:
        """SIGINT (Ctrl-C), SIGTERM and SIGHUP alike: land and stop; a second one stops without landing."""
        self._signal = name
        self._interrupts += 1
        if self._fly_task is None:                   # nothing is flying yet: just stop
            self.abort(Cause.INTERRUPTED, f"interrupted ({name}) before the flight")
            if self._mission_task is not None:
                self._stopping = True
                self._mission_task.cancel()
        elif self._interrupts == 1:
            self.abort(Cause.INTERRUPTED, f"interrupted ({name}): landing; Ctrl-C again to stop without landing")
        else:
            self.ending.reason = "interrupted twice: stopped without landing, the vehicle's failsafe is in charge"
            self.event(self.ending.reason, "WARN")
            self._stopping = True
            self._mission_task.cancel()               # the mission ends the group (`_FlightOver`)

    # --- receive ---------------------------------------------------------------------------------------------------
    async def receive_loop(self) -> None:
        handlers = {mavlink.MAVLink_heartbeat_message: self._on_heartbeat,
                    mavlink.MAVLink_odometry_message: self._on_odometry,
                    mavlink.MAVLink_highres_imu_message: self._on_imu,
                    mavlink.MAVLink_command_ack_message: self._on_ack,
                    mavlink.MAVLink_extended_sys_state_message: self._on_ext_state,
                    mavlink.MAVLink_statustext_message: self._on_statustext}
        conn, times, clock = self.conn, self.times, self.clock
        while True:
            try:
                items = await conn.recv()
            except EndpointClosed:
                return
            while items is not None:
                now = times.last_rx_s = clock()
                for msg in items:
                    handler = handlers.get(type(msg))
                    if handler is not None and self._from_target(msg):
                        handler(msg, now)
                items = conn.recv_nowait()

    def _from_target(self, msg) -> bool:
        if self.target is None:
            return type(msg) is mavlink.MAVLink_heartbeat_message
        if type(msg) is mavlink.MAVLink_heartbeat_message:
            return self.watch.admit(self.target, msg)
        return msg.get_srcSystem() == self.target[0] and msg.get_srcComponent() == self.target[1]

    def _on_heartbeat(self, msg, now: float) -> None:
        if self.setup.signing_key is None and msg.get_header().incompat_flags & MAVLINK_IFLAG_SIGNED:
            self.commands.vehicle_signs = True     # our commands will go unanswered: the timeout line says why
        if self.setup.signing_key is not None and not msg.get_signed():
            return     # on a signed link HEARTBEAT may come unsigned (mavlink_bridge.signing), so anyone could forge
            #            one; armed state and mode are taken from signed ones only (counted: unsigned_accepted)
        if self.target is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return                               # a GCS or companion, not a vehicle
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
        self.watch.on_heartbeat(msg, now, self.estimator.odometry_time_usec)
        self._vehicle_seen.set()
        if self.ending.cause is None:
            self.watch.check_take_over(self.flight_time(), self.phase)

    def _on_odometry(self, msg, now: float) -> None:
        sample = self.intake.on_odometry(msg, now)
        if sample is not Sample.REFUSED and self.times.last_tx_s > -math.inf and self.setup.lockstep:
            self.loop_stats.rtt_s.append(now - self.times.last_tx_s)
        if sample is Sample.COMPLETE:
            self._sample_ready()

    def _on_imu(self, msg, now: float) -> None:
        if self.intake.on_imu(msg, now) is Sample.COMPLETE:
            self._sample_ready()

    def _sample_ready(self) -> None:
        self._telemetry.set()
        if self._inline_steps and self._gate.is_set():
            self.control_tick()        # in the receive path: no task switch between a sample and its setpoint
        else:
            self._sample.set()

    def _on_ack(self, msg, now: float) -> None:
        self.commands.deliver(msg)

    def _on_ext_state(self, msg, now: float) -> None:
        self.status.on_extended_sys_state(msg)

    def _on_statustext(self, msg, now: float) -> None:
        text = self.status.on_statustext(msg)
        if not self.texts.show(text, now):
            self.summary.texts_repeated += 1
            return
        level = "WARN" if msg.severity <= mavlink.MAV_SEVERITY_WARNING else "INFO"
        self.hook.on_statustext(text, level, self.vehicle_time())
        self.event(f"vehicle: {text}", level)

    # --- heartbeat ---------------------------------------------------------------------------------------------------
    async def heartbeat_loop(self) -> None:
        beat = messages.heartbeat(mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        while True:
            self.conn.send(beat)
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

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
            self.control_tick()

    def control_tick(self, t: float | None = None) -> None:
        """The one entry into a control step (the clocks: offboard.flight.core.control_step). Lockstep (t None):
        the new complete sample's step at its telemetry time, once per sample, from the receive path or the
        lockstep task. Fixed rate (offboard.flight.realtime_loop): a step at t [s] since the loop started, on the
        latest telemetry. The setpoint echoes the telemetry time. None once the flight is over (Phase.DONE): the
        group's loops may still run until it has cancelled them."""
        if self.phase is Phase.DONE:
            return
        usec = self.estimator.odometry_time_usec
        if t is None:
            if usec <= self._stepped_usec:
                return
            self._stepped_usec = usec
            t = usec * 1e-6
        self._step(t, max(usec, 0))

    def _step(self, t: float, time_usec: int) -> None:
        """One control step at flight time t [s]: the phase's setpoint, echoing telemetry time `time_usec`."""
        if self._t_stream0 is None:
            self._t_stream0 = t
        kind = SETPOINT_OF_PHASE[self.phase]
        if kind is not SetpointKind.NONE:
            est, status = self.estimator.estimate, self.status
            landed = status.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            result = self.control.step(kind, t, time_usec, est, landed, self.supervisor.stale)
            self._send(result.msg)
            self._after_step(result, t, est, time_usec)
            self.judge.observe(self.phase, t, est.p_enu[0, 2], est.v_enu[0, 2], status.armed,
                               None if result.ref is None else result.ref.p_enu[2], landed)
        self.loop_stats.steps += 1
        waiter = self._waiter
        if waiter is not None and not waiter.future.done() and waiter.predicate(t):
            if self.setup.lockstep:
                self._gate.clear()
            waiter.future.set_result(t)

    def _after_step(self, result: StepResult, t: float, est, time_usec: int) -> None:
        if result.phase is not None:
            self.phase = result.phase
            self.event(f"{result.phase.value}: t = {t - self.control.t_control0:.2f} s")
        if result.diverged is not None:
            self.abort(Cause.DIVERGED, result.diverged)        # the shutdown lands; until then the last command holds
        elif result.failed is not None:
            self.abort(Cause.DIVERGED, result.failed)            # a failed controller: landed as a diverged one
        elif result.cmd is not None and self._tick_hook is not None:
            # the controller and a callable: a hook that logs at a lower rate reads them only for the steps it keeps
            self._tick_hook(time_usec * 1e-6, est, result.ref, result.cmd, self.setup.controller, self._link_stats)

    def _send(self, msg) -> None:
        self.conn.send(msg)
        self.times.last_tx_s = self.clock()

    # --- mission -----------------------------------------------------------------------------------------------------
    async def step_until(self, predicate: Callable[[float], bool], timeout_s: float | None = None) -> bool:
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

    async def command(self, command: int, params: Sequence[float], what: str, *, quick: bool = False) -> None:
        """Send a command and wait for ACCEPTED; FlightError(REFUSED) quoting the vehicle's last STATUSTEXT."""
        if self.setup.lockstep:
            self._gate.clear()                      # between two setpoints (docs/lockstep.md 5)
        await self.commands.send(self.target, command, params, what, quick=quick)

    async def connect(self) -> None:
        """Until the vehicle's first HEARTBEAT; then its control step, addressed to it."""
        try:
            await wait_for_vehicle(self._vehicle_seen, self.setup.endpoint, self.setup.connect_timeout_s, self.event)
        except FlightError as exc:
            raise FlightError(exc.cause, f"{exc}; {self._link_hint()}") from None
        refusal = type_refusal(self.status, self.target)
        if refusal is not None:
            raise FlightError(Cause.NO_VEHICLE, refusal)
        self.control = ControlStep(self.setup.controller, self.setup.nominal, self.setup.mode, self.setup.rate_hz,
                                   self.setup.guard, target=self.target, lockstep=self.setup.lockstep,
                                   stats=self.loop_stats)
        self.event(f"vehicle {self.target[0]}/{self.target[1]} on {self.setup.endpoint}; link "
                   f"{self.conn.endpoint.describe()}")

    def _link_hint(self) -> str:
        """Who the link talks to and what the signing rules refused, for a vehicle that never answered (a wrong
        --peer, a relay whose frames came late)."""
        stats = self.conn.link.stats
        refused = {name: getattr(stats, name) for name in stats.SIGNING_REFUSALS if getattr(stats, name)}
        text = f"link {self.conn.endpoint.describe()}"
        if refused:
            text += "; refused by the signing rules: " + ", ".join(f"{v} {k}" for k, v in refused.items())
        return text

    async def configure(self) -> None:
        """Telemetry at the control rate, then wait for the first complete sample (kicking a lockstep plant)."""
        await request_telemetry(self.command, self.event, self.setup.rate_hz)
        await wait_for_telemetry(self._telemetry, lambda: self._send(self.control.encoder.idle(
            max(self.estimator.odometry_time_usec, 0))), self.setup.lockstep, self.clock)

    async def fly(self) -> None:
        """Stream, OFFBOARD, arm, take off, fly the trajectory (the sequencer's table)."""
        self.phase = Phase.PRESTREAM
        await self.step_until(lambda t: t >= self._t_stream0 + self.plan.prestream_s)
        self.phase = Phase.OFFBOARD
        await self.command(mavlink.MAV_CMD_DO_SET_MODE, [BASE_MODE_CUSTOM, Px4Mode.OFFBOARD.main, 0],
                           "switching to OFFBOARD")
        self.phase = Phase.ARM
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], "arming")
        for change in self.status.on_arming_accepted(True):
            self.event(change)
        self.phase = Phase.TAKEOFF
        self.event(f"take-off: {self.plan.takeoff_s:.2f} s onto {self.setup.trajectory.name}")
        control = self.control
        await self.step_until(lambda t: control.t_control0 is not None
                               and t - control.t_control0 >= self.plan.controlled_s)
        self.event("trajectory done")

    def flight_time(self) -> float:
        usec = self.estimator.odometry_time_usec
        return usec * 1e-6 if self.setup.lockstep else self.clock()

    async def mission(self, tg: asyncio.TaskGroup) -> None:
        """Connect, configure, fly, shut down; then end the task group (`_FlightOver`), which cancels the other
        loops. A second interrupt cancels this task: the group ends the same way."""
        self._mission_task = asyncio.current_task()
        try:
            if self.ending.cause is not None:          # Ctrl-C during the warm-up: nothing was sent yet
                raise _FlightOver
            await self.connect()
            await self.configure()
            refusal = start_refusal(self.status)
            if refusal is not None:
                raise FlightError(Cause.REFUSED, refusal)
            reference, self.plan, self.judge = prepare_reference(self.setup, self.estimator.estimate)
            self.control.start(reference, self.plan)
            # What exists now (modules, numba dispatchers, numpy) lives for the whole flight: keep it out of the
            # collector's generations, so a full collection during the flight scans only the flight's own objects.
            gc.collect()
            gc.freeze()
            tg.create_task(self.lockstep_loop() if self.setup.lockstep else fixed_rate_loop(
                self.setup.rate_hz, self.control_tick, self.loop_stats, self.watch.act, self.clock))
            tg.create_task(self.watch.run())
            await self._fly_then_shutdown(tg)
        except asyncio.CancelledError:
            if self._stopping:                        # stopped by an interrupt (`on_signal`), not from outside
                raise _FlightOver from None
            raise
        finally:
            gc.unfreeze()
        raise _FlightOver

    async def _fly_then_shutdown(self, tg: asyncio.TaskGroup) -> None:
        self._fly_task = tg.create_task(self._fly())
        try:
            refused = await self._fly_task
        except asyncio.CancelledError:
            if asyncio.current_task().cancelling():
                raise                                 # the mission itself is cancelled (second Ctrl-C)
        else:
            if refused is not None:
                self.abort(refused.cause, str(refused))
        cause = self.ending.cause or Cause.DONE
        silent = self.clock() - self.times.last_rx_s > TELEMETRY_LOST_S
        problem = await self.shutdown.run(cause, silent, self.plan.land_timeout_s)
        if cause is Cause.DONE and self.ending.cause is not None:
            cause = self.ending.cause                 # lost during the landing: that is the cause
        self.phase = Phase.DONE
        self._gate.set()
        self.hook.flush()
        self.shutdown.conclude(cause, problem, self.ending, self.judge, interrupts=self._interrupts,
                               signal=self._signal, taken_over=self.watch.taken_over)

    async def _fly(self) -> FlightError | None:
        """The flight sequence as a task of the group: a step it could not take is returned, not raised (a raise
        would end the group before the shutdown has landed the vehicle)."""
        try:
            await self.fly()
        except FlightError as exc:
            return exc
        return None

    def finish_summary(self, wall_s: float) -> FlightSummary:
        track = self.control.track if self.control is not None else None
        return finish_summary(self.summary, plan=self.plan, track=track, loop=self.loop_stats,
                              link=self.conn.link.stats, refused=self.estimator.stats.faults_by_reason(),
                              heartbeat_gaps=self.supervisor.heartbeat_gaps, wall_s=wall_s,
                              heartbeats=self.watch.heartbeats)


class _FlightOver(Exception):
    """The mission is over (flown and shut down, or stopped): raised into the task group to end it, which cancels
    the receive, heartbeat, control and watch loops; no task is cancelled by hand."""


async def _run_tasks(flight: _Flight) -> None:
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(flight.receive_loop())
            tg.create_task(flight.heartbeat_loop())
            tg.create_task(flight.mission(tg))
    except* _FlightOver:
        pass


async def open_connection(setup: FlightSetup) -> MavConnection:
    """The app's end of the link (OSError, e.g. AddressInUseError, with a one-line message)."""
    # Real time: a signed frame older than the freshness window is refused (a relay holding frames back); lockstep
    # needs none: every step waits for the telemetry it answers (docs/security.md, "Fresh signatures").
    signer = None if setup.signing_key is None else Signer(
        setup.signing_key, freshness_s=None if setup.lockstep else FRESHNESS_REALTIME_S)
    if setup.peer is not None and not setup.endpoint.startswith("udpout"):
        return await MavConnection.open(setup.endpoint, sysid=CLIENT_SYSID, compid=CLIENT_COMPID,
                                        partner=Partner.PINNED, remote=setup.peer, signer=signer)
    return await MavConnection.open(setup.endpoint, sysid=CLIENT_SYSID, compid=CLIENT_COMPID,
                                    partner=Partner.FIRST, signer=signer, latch_on_frame=True)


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
    # Service managers and `timeout` send SIGTERM, a closed terminal SIGHUP: each lands like Ctrl-C.
    for sig, name in INTERRUPTS:
        loop.add_signal_handler(sig, flight.on_signal, name)
    try:
        with jit.compiling("the app's", kernel_modules(setup)):    # a cold numba cache says so on stderr
            warm_up(setup)
        await _run_tasks(flight)
    except* FlightError as group:
        exc = group.exceptions[0]
        flight.ending.cause, flight.ending.reason = exc.cause, str(exc)
    except* Exception as group:                      # a bug: one line saying where, and a best-effort Land
        flight.ending.cause, flight.ending.reason = Cause.ERROR, internal_error(group.exceptions[0])
        emergency_land(flight.conn.send, flight.status.armed, flight.target)
    finally:
        for sig, _ in INTERRUPTS:
            loop.remove_signal_handler(sig)
        conn.close()
    summary = flight.finish_summary(time.monotonic() - t_wall)
    cause, reason = flight.ending.result()
    return FlightOutcome(cause.value, reason, summary, flight.loop_stats)
