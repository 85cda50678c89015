"""The `sitl-plant` process: the uncertain quadrotor behind a PX4-like MAVLink face, on two UDP links.

Links (as PX4 SITL instance 0): offboard/API 14580 -> 127.0.0.1:14540 and ground station 18570 -> 127.0.0.1:14550,
each bound on loopback by default, sysid 1 / compid 1. The offboard link talks to its configured remote only
(`Partner.PINNED`, issue 28; `--latch-first`: PX4's first-sender rule); the ground-station link latches its partner
by PX4's rule (`mavlink_bridge.transport.Partner.PX4`: a second client on the same port gets nothing) and takes
flight-critical input from its configured peer only (docs/security.md, "Plant links"). Who each link talks to is
said on stderr and in the recording when it is known, and a ground station that latches mid-flight is announced
on both links (`_watch_partner`).

Clocks:
- real time: one control tick every 4 ms of wall time on a monotonic deadline schedule (k-th tick due at
  start + k * 4 ms; a late tick runs at once, a lag over 0.1 s is dropped rather than caught up); each tick runs
  the on-board controller once, the physics 4 RK4 steps of 1 ms, the commander, then the due telemetry.
- lockstep (docs/lockstep.md): simulated time advances only by accepted setpoints on the offboard link, one
  lockstep period each; after the advance the offboard link gets one datagram with HIGHRES_IMU, every other
  due stream and ODOMETRY last. Without setpoints for `timeout` wall seconds (after they had flowed) the plant
  runs in real time until they resume. Before the first setpoint, HEARTBEAT and the telemetry set (same stamps,
  time frozen) are repeated once per wall second so a late client still gets its first ODOMETRY.

Everything that changes the vehicle's state goes through here in one thread, in the order datagrams arrive, into
`sitl_plant.core.VehicleCore` (physics, commander, flight tasks, on-board controller, resets: no I/O); the server
keeps the links, impairments, clocks and telemetry scheduling.
`PlantHook.on_step(t, plant)` is called after every physics advance and `on_event(t, text, level)` for every
STATUSTEXT and mode change, for the ground-truth logger (sitl_plant.recording).

Injected faults (`[faults]`, sitl_plant.faults, for tests): a weak motor goes into the model
(`motor_effectiveness` from `motor_fault_t0_s`); sensor faults corrupt the ODOMETRY and HIGHRES_IMU the offboard
link sends (never the ground-station link, never the physics or the on-board loops, which use the true state).

A simulated state that is no longer finite never stops the process: the core resets it (its docstring has the
rule) and the links stay up.
"""
from __future__ import annotations

import asyncio
import functools
import math
import os
import time
from dataclasses import asdict

from mavlink_bridge import messages, px4
from mavlink_bridge.codec import mavlink
from mavlink_bridge.link import Link, LinkEvent
from mavlink_bridge.signing import FRESHNESS_REALTIME_S, Signer, SigningStreams, load_key
from mavlink_bridge.transport import Partner
from sitl_plant import commander, setpoints, telemetry, warm_up
from sitl_plant.command_intake import NavigatorCommand, command_int_params, commander_event, mavlink_command
from sitl_plant.config import PlantConfig
from sitl_plant.core import PlantHook, VehicleCore
from sitl_plant.faults import FaultInjector
from sitl_plant.ftp import ftp_reply
from sitl_plant.impairments import Impairer
from sitl_plant.links import DispatchingEndpoint, LinkState, ServerStats
from sitl_plant.missions import MissionStore
from sitl_plant.model import IDX_P, IDX_Q, IDX_V, IDX_W
from sitl_plant.sensors import Sensors
from sitl_plant.vehicle import jit

M = mavlink
MAX_REALTIME_LAG_S = 0.1          # a real-time tick later than this drops the lost time instead of catching up
# --exit-when-orphaned before any client came: a cold first run compiles the client's kernels for minutes on a busy
# machine (370 s measured once at load 10), and a runner that died is covered by PR_SET_PDEATHSIG (offboard.cli.children).
NO_CLIENT_YET_S = 900.0
REFUSAL_TEXT_PERIOD_S = 1.0       # at most one STATUSTEXT per second per refusal reason (wall time)
# PARAM_REQUEST_LIST is streamed, as PX4's MavlinkParametersManager does (one parameter per send() call, at the
# link's pace), not answered at once: PARAM_LIST_BURST PARAM_VALUEs every PARAM_LIST_PERIOD_S of wall time (500/s,
# the 69 parameters in about 0.14 s). A request while a list is under way restarts it (PX4 resets its index), so one
# datagram of 571 requests costs one list, not 571 (issue 17 case 4).
PARAM_LIST_BURST = 5
PARAM_LIST_PERIOD_S = 0.01
_SEVERITY_LEVEL = {0: "CRITICAL", 1: "CRITICAL", 2: "CRITICAL", 3: "ERROR", 4: "WARN", 5: "INFO", 6: "INFO",
                   7: "DEBUG"}


class PlantServer:
    """One vehicle, its commander and its two MAVLink links; `await serve(stop)` runs it until `stop` is set."""

    def __init__(self, config: PlantConfig, hooks: tuple[PlantHook, ...] = ()) -> None:
        self.config = config
        self.hooks = hooks
        self.stats = ServerStats()
        seeds = config.seeds()
        self.nominal = config.nominal_params()
        self.core = VehicleCore(config, self._reply, hooks=hooks)
        self.params, self.plant, self.commander = self.core.params, self.core.plant, self.core.commander
        self.param_store, self.battery = self.core.param_store, self.core.battery
        self._u_max = self.params.motor_speed_max_rad_s
        self.faults = FaultInjector(config.faults.sensor) if config.faults.sensor else None
        self.steps_per_tick, self.tick_s = self.core.steps_per_tick, self.core.tick_s
        self.sensors = Sensors(config.imu, seeds["sensors"])
        self._link_seed = seeds["link"]
        self.links: list[LinkState] = []
        self._text_id = 0                            # the last chunked STATUSTEXT's id (1..65535, cycling)
        self.missions = MissionStore(self._missions_changed)    # the mission is flown by the core's navigator
        self._status_key = self.commander.status_key()
        self._last_client_rx = time.monotonic()      # the offboard link's last datagram (wall), or the start
        self._client_seen = False                    # a datagram came in on the offboard link
        self.orphaned: str | None = None             # why the orphan watch stopped the plant
        self._snapshot: telemetry.Snapshot | None = None
        self._snapshot_advance = -1                  # core.advances when it was built
        self._imu_cache: tuple[float, object] | None = None
        self._last_odometry_t = -1.0
        # lockstep
        self.lockstep = config.lockstep.enabled
        self._lockstep_active = self.lockstep
        self._flowing = False
        self._last_setpoint_wall = 0.0
        # AUTOPILOT_VERSION.uid: random per process, fixed in lockstep (identical telemetry for identical runs)
        self._uid = int.from_bytes(os.urandom(8), "little") if not self.lockstep else 0x5171_7000_0000_0001
        self._busy_s = 0.0
        self._load_t0 = time.monotonic()
        self._stop = asyncio.Event()
        self._fatal: Exception | None = None
        self._load_permille = 0
        self.say = None                              # a line for the plant's console (stderr), set by `run`

    # --- lifecycle -----------------------------------------------------------------------------------------------
    async def open(self) -> None:
        """Bind both sockets (AddressInUseError for a taken port), load every numba kernel (`sitl_plant.warm_up`), then send
        the first HEARTBEAT and telemetry."""
        m = self.config.mavlink
        key = load_key(m.signing_key) if m.signing_key else None
        streams = SigningStreams()          # one replay table for both links (mavlink_bridge.signing)
        plan = [("offboard", m.offboard_port, m.offboard_remote_port, telemetry.ONBOARD_RATES_HZ)]
        if m.gcs:
            plan.append(("gcs", m.gcs_port, m.gcs_remote_port, telemetry.GCS_RATES_HZ))
        try:
            for i, (name, port, remote_port, rates) in enumerate(plan):
                pinned = name == "offboard" and not m.offboard_latch_first
                endpoint = await DispatchingEndpoint.open(f"udpin:{m.bind_host}:{port}",
                                                           remote=(m.remote_host, remote_port),
                                                           partner=Partner.PINNED if pinned else Partner.PX4)
                # Real time: a signed frame older than the freshness window is refused (a relay holding frames
                # back); lockstep: the setpoints' echoed time is the freshness (_on_setpoint), not the wall clock.
                signer = None if key is None else Signer(key, link_id=i, streams=streams,
                                                         freshness_s=None if self.lockstep else FRESHNESS_REALTIME_S)
                link = Link(px4.PX4_SYSID, px4.PX4_COMPID, signer=signer)
                state = LinkState(name, link, endpoint, telemetry.StreamScheduler(rates),
                                  open_input=name != "gcs" or m.open_gcs_link,
                                  read_only=name == "gcs" and m.gcs_read_only)
                imp = self.config.link
                if name == "offboard" and imp.active:
                    state.impair_in = Impairer(imp, self._link_seed) if imp.applies("in") else None
                    state.impair_out = Impairer(imp, self._link_seed + 1) if imp.applies("out") else None
                endpoint.on_datagram = functools.partial(self._on_datagram, state)
                endpoint.peer_reclaims = not state.open_input
                self.links.append(state)
        except OSError:
            self.close()
            raise
        with jit.compiling("the plant's", warm_up.KERNEL_MODULES):     # a cold numba cache says so (docs/performance.md)
            warm_up.warm_up(self.core, self.battery)
        for ls in self.links:
            self._send_set(ls, list(ls.streams.period_s), force=())

    def banner(self) -> str:
        """PX4's boot line per link ("mode: Onboard, ... on udp port 14580 remote port 14540"), on one line."""
        m = self.config.mavlink
        clock = (f"lockstep {self.config.lockstep.period_s * 1e3:g} ms" if self.lockstep else "real time")
        rule = "latches the first sender" if m.offboard_latch_first else \
            f"talks to {m.remote_host}:{m.offboard_remote_port} only"
        parts = [f"mode: Onboard, on udp port {m.offboard_port} remote port {m.offboard_remote_port} ({rule})"]
        if m.gcs:
            gcs = ("read-only" if m.gcs_read_only else "open to any sender" if m.open_gcs_link
                   else f"commands from {m.remote_host}:{m.gcs_remote_port} only")
            parts.append(f"mode: Normal, on udp port {m.gcs_port} remote port {m.gcs_remote_port} ({gcs})")
        signed = ", signed" if m.signing_key else ""
        return f"sitl-plant {self.params.name} ({clock}{signed}, {m.bind_host}): " + "; ".join(parts)

    async def serve(self, stop: asyncio.Event, exit_when_orphaned_s: float | None = None) -> None:
        """Run until `stop` is set. Datagrams are handled in the endpoints' callbacks; the clock is the one task
        (with the orphan watch when `exit_when_orphaned_s` is given). A bug in a handler stops the server and is
        raised here, once."""
        self._stop = stop
        self._last_client_rx = time.monotonic()      # a cold start's compile (minutes) is not a client's absence
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._lockstep_clock() if self.lockstep else self._realtime())
                if exit_when_orphaned_s is not None:
                    tg.create_task(self._orphan_watch(exit_when_orphaned_s))
                tg.create_task(_until(stop))           # ends the group: no task is cancelled by hand
        except* _Stopped:
            pass
        if self._fatal is not None:
            raise self._fatal

    async def _orphan_watch(self, seconds: float) -> None:
        """Stop once nothing has come in on the offboard link for `seconds` of wall time (counted from the start,
        and at least NO_CLIENT_YET_S, when no client ever came) while the vehicle is disarmed on the ground: the
        runner that started this plant and its client are gone (`sitl-plant --exit-when-orphaned`)."""
        while True:
            await asyncio.sleep(min(1.0, seconds / 4))
            c = self.commander
            limit = seconds if self._client_seen else max(seconds, NO_CLIENT_YET_S)
            if not c.armed and c.landed and time.monotonic() - self._last_client_rx >= limit:
                self.orphaned = f"no client for {limit:g} s, disarmed on the ground: exiting"
                self._event(self.orphaned, "WARN")
                self._stop.set()
                return

    def close(self) -> None:
        for ls in self.links:
            ls.endpoint.close()

    def stats_dict(self) -> dict:
        """Counters of the server and of each link, and the final true state (ENU / FLU) as a test hook."""
        x = self.plant.x[0]
        server = asdict(self.stats)
        server["handler_errors"] += self.core.gain_errors
        server["non_finite_states"] = self.core.non_finite_states
        return {"server": server, "sim_time_s": self.plant.t,
                "final_state": {"p_enu_m": x[IDX_P].tolist(), "v_enu_m_s": x[IDX_V].tolist(),
                                "q_enu_flu": x[IDX_Q].tolist(), "armed": self.commander.armed,
                                "mode": self.commander.mode.label},
                "links": {ls.name: {"link": ls.link.stats.as_dict(), "endpoint": ls.endpoint.stats.as_dict(),
                                    "impaired_in": _impairer_stats(ls.impair_in),
                                    "impaired_out": _impairer_stats(ls.impair_out)} for ls in self.links},
                "faults": {"sensor": self.faults.stats() if self.faults is not None else [],
                           "motor_effectiveness": list(self.config.faults.motor_effectiveness),
                           "motor_fault_t0_s": self.config.faults.motor_fault_t0_s}}

    # --- clocks --------------------------------------------------------------------------------------------------
    async def _realtime(self, until=None) -> None:
        """Ticks of `tick_s` paced to the monotonic clock until `until()` is true (forever if None)."""
        loop = asyncio.get_running_loop()
        start, k = loop.time(), 0
        while until is None or not until():
            k += 1
            delay = start + k * self.tick_s - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif delay < -MAX_REALTIME_LAG_S:
                start, self.stats.realtime_overruns = loop.time() - k * self.tick_s, self.stats.realtime_overruns + 1
            if until is not None and until():
                break
            busy0 = time.perf_counter()
            self.core.advance(self.steps_per_tick)
            for ls in self.links:
                self._send_set(ls, ls.streams.due(self.plant.t), force=())
            self._account_busy(time.perf_counter() - busy0)

    async def _lockstep_clock(self) -> None:
        """Wall-clock duties of lockstep: heartbeats before the first setpoint, the real-time fallback."""
        timeout = self.config.lockstep.timeout_s
        while True:
            if not self._flowing:
                await asyncio.sleep(px4.HEARTBEAT_PERIOD_S)
                if not self._flowing:
                    for ls in self.links:
                        self._send_set(ls, list(ls.streams.period_s), force=())
                continue
            remaining = self._last_setpoint_wall + timeout - time.monotonic()
            if remaining > 0:
                await asyncio.sleep(remaining)
                continue
            self._lockstep_active = False
            self.stats.realtime_fallbacks += 1
            await self._realtime(until=lambda: self._lockstep_active)

    def _account_busy(self, seconds: float) -> None:
        """SYS_STATUS.load: the fraction of wall time spent working, over the last second (real time only)."""
        self._busy_s += seconds
        now = time.monotonic()
        if now - self._load_t0 >= 1.0:
            self._load_permille = min(1000, round(1000 * self._busy_s / (now - self._load_t0)))
            self._load_t0, self._busy_s = now, 0.0

    # --- telemetry -----------------------------------------------------------------------------------------------
    def snapshot(self) -> telemetry.Snapshot:
        """The state in MAVLink frames at the current time (cached until the next physics step or state change)."""
        if self._snapshot is None or self._snapshot_advance != self.core.advances:
            self._snapshot_advance = self.core.advances
            self._snapshot = telemetry.Snapshot(self.plant.t, self.plant.x[0], self.commander, self.config.home,
                                                self._imu_sample, self.core.onboard.attitude_sp, self._errors_comm,
                                                self._load_permille, self.battery.state(),
                                                self.plant.u_cmd_rad_s[0] / self._u_max,
                                                self.core.navigator.status())
        return self._snapshot

    def _errors_comm(self) -> int:
        return sum(ls.link.stats.errors for ls in self.links)

    def _imu_sample(self):
        """One sensor sample per simulated instant, shared by every link that sends HIGHRES_IMU then."""
        t = self.plant.t
        if self._imu_cache is None or self._imu_cache[0] != t:
            x = self.plant.x[0]
            sample = self.sensors.sample(t, self.plant.specific_force_flu()[0], x[IDX_W], x[IDX_Q],
                                         self.config.home.alt_amsl_m + x[2])
            self._imu_cache = (t, sample)
        return self._imu_cache[1]

    def _send_set(self, ls: LinkState, due: list[int], force: tuple[int, ...]) -> None:
        """One datagram with the due streams; `force`d ones (lockstep) come first and ODOMETRY last, so that a
        lockstep client has the matching HIGHRES_IMU when the ODOMETRY that triggers its step arrives."""
        if force:
            ids = [m for m in force if m != telemetry.ODOMETRY] + [m for m in due if m not in force]
        else:
            ids = due
        odometry = telemetry.ODOMETRY in ids or telemetry.ODOMETRY in force
        if odometry:
            ids = [m for m in ids if m != telemetry.ODOMETRY] + [telemetry.ODOMETRY]
            self._last_odometry_t = self.plant.t
        elif not ids:
            return
        snap = self.snapshot()
        builders = telemetry.BUILDERS
        msgs = [builders[m](snap) for m in ids]
        if self.faults is not None and ls.name == "offboard":
            for msg in msgs:
                self.faults.apply(snap.t_s, msg)
        self._send(ls, msgs)

    def _send(self, ls: LinkState, msgs: list) -> None:
        data = b"".join(ls.link.encode(m) for m in msgs)
        if ls.impair_out is None:
            ls.endpoint.send(data)
            return
        loop = asyncio.get_running_loop()
        now = loop.time()
        for at, d in ls.impair_out.process(now, data):
            loop.call_at(at, ls.endpoint.send, d)

    def _broadcast(self, msgs: list) -> None:
        for ls in self.links:
            self._send(ls, msgs)

    def _heartbeat_if_changed(self) -> None:
        """A HEARTBEAT at once when mode, armed state or system status changed, on top of the 1 Hz stream, so
        that a client sees a failsafe within its own reaction time rather than up to a second later."""
        key = self.commander.status_key()
        if key != self._status_key:
            self._status_key = key
            self._snapshot = None
            self._broadcast([telemetry.heartbeat(self.snapshot())])
        mode = self.core.mode_changed()
        if mode is not None:
            self._event(f"mode {mode.label}", "INFO")

    def _texts(self, text: str, severity: int) -> list:
        """The STATUSTEXT(s) of one text, chunked with a fresh id when longer than 50 bytes (MAVLink 2)."""
        self._text_id = self._text_id % 0xFFFF + 1
        return messages.statustexts(text, severity=severity, chunk_id=self._text_id)

    def _event(self, text: str, level: str) -> None:
        for hook in self.hooks:
            hook.on_event(self.plant.t, text, level)

    def _reply(self, reply: commander.Reply) -> None:
        """STATUSTEXTs of a commander reply on every link, then the status heartbeat if anything changed, then
        what the navigator has to say."""
        if reply.texts:
            self._broadcast([m for s in reply.texts for m in self._texts(s.text, s.severity)])
            for s in reply.texts:
                self._event(s.text, _SEVERITY_LEVEL.get(s.severity, "INFO"))
        self._heartbeat_if_changed()
        if self.core.navigator.outbox:
            self._navigator_events()

    def _navigator_events(self) -> None:
        """MISSION_ITEM_REACHED once per item, MISSION_CURRENT at every change (on top of its 1 Hz stream) and the
        navigator's texts, on every link (PX4's MavlinkMissionManager sends them on each of its links)."""
        out = []
        for event in self.core.navigator_events():
            if event[0] == "reached":
                out.append(telemetry.mission_item_reached(event[1]))
                self._event(f"mission item {event[1]} reached", "INFO")
            elif event[0] == "current":
                self._snapshot = None
                out.append(telemetry.mission_current(self.snapshot()))
            elif event[0] == "text":
                out += self._texts(event[2], event[1])
                self._event(event[2], _SEVERITY_LEVEL.get(event[1], "INFO"))
        if out:
            self._broadcast(out)

    # --- receiving -----------------------------------------------------------------------------------------------
    def _watch_partner(self, ls: LinkState) -> None:
        """Say who `ls` talks to once it is known or changes (the console and the recording); a ground station
        that latches while the vehicle is armed is announced on every link too (STATUSTEXT WARNING), so the
        offboard app's log names it as well."""
        partner = ls.endpoint.partner
        ls.announced = partner
        host, port = partner
        text = f"{ls.name} link: partner {host}:{port} ({ls.endpoint.describe().rsplit('(', 1)[-1]}"
        armed = self.commander.armed
        level = "WARN" if armed and ls.name == "gcs" else "INFO"
        if level == "WARN":
            text += " while a flight is in progress"
            self._broadcast(self._texts(f"GCS {host}:{port} connected in flight", M.MAV_SEVERITY_WARNING))
        if self.say is not None:
            self.say(f"sitl-plant: {text}")
        self._event(text, level)

    def _on_datagram(self, ls: LinkState, data: bytes) -> None:
        """Every datagram an endpoint accepted, in arrival order (impaired: delivered when due)."""
        if ls.endpoint.partner != ls.announced and ls.endpoint.partner is not None:
            self._watch_partner(ls)
        if ls.name == "offboard":
            self._last_client_rx = time.monotonic()
            self._client_seen = True
        try:
            if ls.impair_in is None:
                self._datagram(ls, data)
            else:
                loop = asyncio.get_running_loop()
                for at, d in ls.impair_in.process(loop.time(), data):
                    loop.call_at(at, self._datagram, ls, d)
        except Exception as exc:          # a bug, not bad input (that is counted): stop and surface it once
            self._fatal = exc
            self._stop.set()

    def _datagram(self, ls: LinkState, data: bytes) -> None:
        for item in ls.link.receive_datagram(data):
            if isinstance(item, LinkEvent):                # counted in the link's statistics
                continue
            handler = _HANDLERS.get(item.get_msgId())
            if handler is None:
                continue
            try:
                handler(self, ls, item)
            except (ValueError, OverflowError, TypeError, IndexError):
                self.stats.handler_errors += 1

    def _for_us(self, msg, target_system: int, target_component: int | None) -> bool:
        """PX4's target filter (sysid or broadcast, compid 1 or broadcast) and its own-ids filter."""
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (px4.PX4_SYSID, px4.PX4_COMPID):
            self.stats.own_ids_ignored += 1
            return False
        ok = target_system in (px4.PX4_SYSID, 0) and (target_component is None
                                                      or target_component in (px4.PX4_COMPID, 0))
        if not ok:
            self.stats.wrong_target += 1
        return ok

    def _claimed(self, ls: LinkState, what: str) -> bool:
        """May `ls` carry flight-critical input now? The ground-station link only from its configured peer
        (remote_host:gcs_remote_port) unless opened, and from nobody when read-only (docs/security.md, "Plant
        links"); a refusal is counted, reported on that link (STATUSTEXT, at most once a second) and logged as a
        plant event."""
        if ls.read_only:
            self.stats.read_only_refused += 1
            reason, peer = "read-only", ""
        elif ls.open_input or ls.endpoint.partner == ls.endpoint.remote:
            return True
        else:
            self.stats.unclaimed_refused += 1
            reason, peer = "unclaimed", f", not its peer {ls.endpoint.remote[0]}:{ls.endpoint.remote[1]}"
        now = time.monotonic()
        if now - ls.refusal_text_t.get(reason, -math.inf) >= REFUSAL_TEXT_PERIOD_S:
            ls.refusal_text_t[reason] = now
            text = f"Refused: {ls.name} link {reason} ({what})"
            self._send(ls, self._texts(text, M.MAV_SEVERITY_WARNING))
            host, port = ls.endpoint.partner or ("?", 0)
            self._event(f"{text} from {host}:{port}{peer}", "WARN")
        return False

    def _ack(self, ls: LinkState, msg, command: int, result: int) -> None:
        self._send(ls, [messages.command_ack(command, result, target_system=msg.get_srcSystem(),
                                             target_component=msg.get_srcComponent())])

    # commands
    def _on_command_long(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(ls, msg, msg.command, params)

    def _on_command_int(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            self._command(ls, msg, msg.command, command_int_params(msg, self.config.home.alt_amsl_m))

    def _on_set_mode(self, ls: LinkState, msg) -> None:
        """SET_MODE (deprecated): PX4 turns it into DO_SET_MODE and the commander ACKs that command."""
        if self._for_us(msg, msg.target_system, None):
            if not self._claimed(ls, "SET_MODE"):
                self._ack(ls, msg, M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED)
                return
            event = commander.SetMode(msg.base_mode, (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            reply = self.core.handle(event)
            self._ack(ls, msg, M.MAV_CMD_DO_SET_MODE, reply.result)
            self._reply(reply)

    def _command(self, ls: LinkState, msg, command: int, p: tuple) -> None:
        self.stats.commands += 1
        event = commander_event(command, p)
        if event is not None and not self._claimed(ls, f"command {command}"):
            self._ack(ls, msg, command, M.MAV_RESULT_DENIED)
            return
        if event is not None:
            if isinstance(event, commander.Reply):          # refused before reaching the commander
                self._ack(ls, msg, command, event.result)
                self._reply(event)
                return
            if isinstance(event, NavigatorCommand):
                reply = self.core.navigator_command(event.command, event.params)
                self._ack(ls, msg, command, reply.result)
                self._reply(reply)
                return
            note = self.core.takeoff_altitude(p[6]) if isinstance(event, commander.Takeoff) else None
            reply = self.core.handle(event)
            self._ack(ls, msg, command, reply.result)
            self._reply(reply)
            if note is not None and reply.result == M.MAV_RESULT_ACCEPTED:     # PX4's navigator, after the switch
                self._reply(commander.Reply(reply.result, (commander.StatusText(M.MAV_SEVERITY_INFO, note),)))
            return
        result, extra, warnings = mavlink_command(command, p, ls.streams, self.plant.t, self._uid, self.snapshot)
        if result == M.MAV_RESULT_UNSUPPORTED:
            self.stats.commands_unsupported += 1
        self._ack(ls, msg, command, result)
        extra += [m for text in warnings for m in self._texts(text, M.MAV_SEVERITY_WARNING)]
        if extra:                                    # PX4 ACKs first, the stream sends the message after
            self._send(ls, extra)

    # setpoints
    def _on_setpoint(self, ls: LinkState, msg, decoded) -> None:
        if not self._claimed(ls, "setpoint"):
            return
        if isinstance(decoded, setpoints.Refusal):
            self.stats.setpoints_refused += 1
            now = time.monotonic()
            if now - ls.refusal_text_t.get(decoded.reason, -math.inf) >= REFUSAL_TEXT_PERIOD_S:
                ls.refusal_text_t[decoded.reason] = now
                self._send(ls, self._texts(decoded.reason, M.MAV_SEVERITY_WARNING))
            return
        lockstep = self.lockstep and ls.name == "offboard"
        if lockstep and ls.link.signer is not None and \
                decoded.echo_time_s < self._last_odometry_t - FRESHNESS_REALTIME_S:
            self.stats.stale_setpoints += 1   # signed lockstep: freshness in simulated time (docs/security.md)
            return
        self.stats.setpoints_accepted += 1
        self.core.accept_setpoint(decoded)
        if lockstep:
            self._lockstep_step(ls, decoded)

    def _lockstep_step(self, ls: LinkState, sp: setpoints.Setpoint) -> None:
        self._last_setpoint_wall = time.monotonic()
        self._flowing = True
        if not self._lockstep_active:
            self._lockstep_active = True      # the real-time fallback stops at its next tick
        if sp.echo_time_s < self._last_odometry_t - 1e-3:
            self.stats.late_setpoints += 1
        self.stats.lockstep_steps += 1
        self.core.advance(self.core.lockstep_steps)
        force = (telemetry.HIGHRES_IMU, telemetry.ODOMETRY)
        for other in self.links:
            self._send_set(other, other.streams.due(self.plant.t), force=force if other is ls else ())

    def _on_attitude_target(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            self._on_setpoint(ls, msg, setpoints.attitude_target(msg))

    def _on_position_target(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            self._on_setpoint(ls, msg, setpoints.position_target(msg, self.plant.x[0, IDX_Q]))

    def _on_actuator_target(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            self._on_setpoint(ls, msg, setpoints.actuator_target(msg))

    # parameters
    def _on_param_request_list(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            running = ls.param_list_next is not None
            ls.param_list_next = 0
            if not running:
                asyncio.get_running_loop().call_soon(self._param_list_burst, ls)

    def _param_list_burst(self, ls: LinkState) -> None:
        """The next PARAM_LIST_BURST PARAM_VALUEs of the list under way on `ls`, one datagram each (as before)."""
        names, k = self.param_store.names, ls.param_list_next
        if k is None:
            return
        for name in names[k:k + PARAM_LIST_BURST]:
            self._send(ls, [self.param_store.value_message(name)])
        k += PARAM_LIST_BURST
        ls.param_list_next = k if k < len(names) else None
        if ls.param_list_next is not None:
            asyncio.get_running_loop().call_later(PARAM_LIST_PERIOD_S, self._param_list_burst, ls)

    def _on_param_request_read(self, ls: LinkState, msg) -> None:
        if self._for_us(msg, msg.target_system, msg.target_component):
            name = self.param_store.read(_param_id(msg.param_id), msg.param_index)
            if name is not None:
                self._send(ls, [self.param_store.value_message(name)])

    def _on_param_set(self, ls: LinkState, msg) -> None:
        if not self._for_us(msg, msg.target_system, msg.target_component):
            return
        if not self._claimed(ls, "PARAM_SET"):
            name = self.param_store.read(_param_id(msg.param_id), -1)     # PX4 answers a refused set with the value
            self._send(ls, [] if name is None else [self.param_store.value_message(name)])
            return
        param_id = _param_id(msg.param_id)
        name, refusal, error = self.param_store.handle_set_error(param_id, msg.param_value, msg.param_type)
        out = []
        if error is not None:     # MAVLink's PARAM_ERROR first: a client that knows it (MAVSDK 4) stops retrying
            out.append(M.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                     param_id.encode()[:16], -1, error))
        out += [] if name is None else [self.param_store.value_message(name)]     # PX4: the value as it is now
        if refusal is not None:
            out += self._texts(refusal, M.MAV_SEVERITY_WARNING)
        self._send(ls, out)

    # missions (sitl_plant.missions: stored and returned; the mission in use is flown by the core's navigator)
    def _on_mission(self, ls: LinkState, msg) -> None:
        if not self._for_us(msg, msg.target_system, msg.target_component):
            return
        writes = msg.get_type() in ("MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_ITEM_INT", "MISSION_ITEM")
        if writes and not self._claimed(ls, msg.get_type()):
            mission_type = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
            self._send(ls, [M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                          M.MAV_MISSION_DENIED, mission_type)])
            return
        self._send(ls, self.missions.handle(msg))

    def _missions_changed(self, mission_type: int, items: list) -> None:
        if mission_type == M.MAV_MISSION_TYPE_MISSION:
            self.core.set_mission(items)
            self._navigator_events()

    def _on_mission_set_current(self, ls: LinkState, msg) -> None:
        """MISSION_SET_CURRENT (deprecated; QGroundControl and MAVProxy's `wp set` still send it): PX4 answers with
        MISSION_CURRENT, or MISSION_ACK(INVALID_SEQUENCE) for an index outside the mission."""
        if not self._for_us(msg, msg.target_system, msg.target_component):
            return
        if not self._claimed(ls, "MISSION_SET_CURRENT"):
            return
        if self.core.navigator.set_current(msg.seq):
            self._navigator_events()
        else:
            self._send(ls, [M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                          M.MAV_MISSION_INVALID_SEQUENCE,
                                                          M.MAV_MISSION_TYPE_MISSION)])

    # MAVLink FTP
    def _on_file_transfer(self, ls: LinkState, msg) -> None:
        """`ftp_reply`: a NAK for every file, so a ground station that asks for a component information or
        parameter file falls back to PARAM_REQUEST_LIST at once instead of after its timeout."""
        if msg.target_system not in (px4.PX4_SYSID, 0) or msg.target_component not in (px4.PX4_COMPID, 0):
            self.stats.wrong_target += 1
            return
        reply = ftp_reply(bytes(msg.payload))
        if reply is not None:
            self._send(ls, [M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                     list(reply))])

    # time sync
    def _on_timesync(self, ls: LinkState, msg) -> None:
        """Answer a TIMESYNC request (tc1 = 0) with our boot time [ns] (PX4 Timesync.cpp); answers are ignored."""
        if msg.tc1 == 0:
            self._send(ls, [messages.timesync(tc1_ns=round(self.plant.t * 1e9), ts1_ns=msg.ts1)])


class _Stopped(Exception):
    """`stop` was set: raised into the server's task group to end it (the clock and the orphan watch with it)."""


async def _until(stop: asyncio.Event) -> None:
    await stop.wait()
    raise _Stopped


def _impairer_stats(imp: Impairer | None) -> dict[str, int]:
    if imp is None:
        return {}
    return {"dropped": imp.dropped, "duplicated": imp.duplicated, "reordered": imp.reordered}


def _param_id(raw) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\0", 1)[0]






_HANDLERS = {
    M.MAVLINK_MSG_ID_COMMAND_LONG: PlantServer._on_command_long,
    M.MAVLINK_MSG_ID_COMMAND_INT: PlantServer._on_command_int,
    M.MAVLINK_MSG_ID_SET_MODE: PlantServer._on_set_mode,
    M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: PlantServer._on_attitude_target,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: PlantServer._on_position_target,
    M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET: PlantServer._on_actuator_target,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: PlantServer._on_param_request_list,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: PlantServer._on_param_request_read,
    M.MAVLINK_MSG_ID_PARAM_SET: PlantServer._on_param_set,
    M.MAVLINK_MSG_ID_TIMESYNC: PlantServer._on_timesync,
    M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: PlantServer._on_file_transfer,
    M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: PlantServer._on_mission_set_current,
    **{msgid: PlantServer._on_mission for msgid in (
        M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST,
        M.MAVLINK_MSG_ID_MISSION_COUNT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM,
        M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, M.MAVLINK_MSG_ID_MISSION_ACK)},
}
