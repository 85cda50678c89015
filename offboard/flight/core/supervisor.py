"""The offboard app's link supervisor as pure rules: what the app observed in, verdicts out (after h11).

No socket, no clock, no await: `offboard.flight.app` builds a `LinkObservation` from its estimator and the vehicle's
status every SUPERVISOR_PERIOD_S, calls `LinkSupervisor.check(now, observation)` and acts on the verdicts (a LOST
ends the flight, a STALE holds the last command); on each HEARTBEAT it calls `on_heartbeat`, the take-over rule.
The numbers and what each protects:

| rule                | verdict        | when                                                                        |
|---------------------|----------------|-----------------------------------------------------------------------------|
| vehicle lost        | LOST           | no HEARTBEAT for HEARTBEAT_LOST_S and no message at all for SILENCE_LOST_S  |
| heartbeat gap       | HEARTBEAT_GAP  | no HEARTBEAT for HEARTBEAT_LOST_S while messages still arrive (once a gap)  |
| telemetry lost      | LOST           | no valid ODOMETRY (or, in real time, HIGHRES_IMU) for TELEMETRY_LOST_S      |
| telemetry stale     | STALE / FRESH  | no valid ODOMETRY for TELEMETRY_STALE_S: hold the last command; and back    |
| taken over          | TAKEN_OVER     | in OFFBOARD and armed since the take-off began, then every HEARTBEAT for    |
|                     |                | TAKEOVER_CONFIRM_S says otherwise (one heartbeat is not enough)             |
| heartbeat identity  | HEARTBEAT_IGNORED | the vehicle's system id from another component: ignored (HeartbeatGate)  |
| mode change         | HEARTBEAT_IGNORED | a new mode in one HEARTBEAT only: taken once the next one says it too   |
|                     |                | (HeartbeatGate; the ignored ones are reported)                              |

Disarmed before any telemetry every limit is GROUND_SILENCE_S (a plant compiling its kernels). In lockstep the
plant only answers setpoints: silence and telemetry age count from the last setpoint still unanswered, and the
heartbeat age in telemetry time (a slow lockstep is not a lost vehicle).
"""
from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

from mavlink_bridge.px4 import Px4Mode

HEARTBEAT_LOST_S = 1.5          # 1.5 missed PX4 heartbeats (1 Hz, HEARTBEAT.hpp) ...
# ... and nothing else from the vehicle for this long. A lossy link drops heartbeats (at 10 % loss nearly every 40 s
# flight loses at least one, a 2 s gap) while the telemetry behind them says the vehicle is there: a heartbeat gap
# with live telemetry is a warning, counted in the summary.
SILENCE_LOST_S = 0.5
TELEMETRY_STALE_S = 0.1         # hold the last command after this long without ODOMETRY ...
TELEMETRY_LOST_S = 0.5          # ... and stop (Land) after this long without ODOMETRY or HIGHRES_IMU, well inside
                                # PX4's COM_OF_LOSS_T = 1 s (without HIGHRES_IMU alone the estimator's ODOMETRY
                                # fallback flies it until then: no hold)
SUPERVISOR_PERIOD_S = 0.02      # how often the app calls `check`
# A disarmed vehicle that has sent no telemetry yet may pause much longer without harm: an sitl-plant compiles its
# numba kernels before its first telemetry (15-35 s on a fresh 2-core machine, measured). Once telemetry flows the
# normal limits hold, disarmed or not: a plant killed on the ground is lost within 0.5 s of the app's next
# setpoint, not after 120 s.
GROUND_SILENCE_S = 120.0
# One HEARTBEAT never ends a flight: a take-over counts once the vehicle has said so in every heartbeat for this
# long (1.5 PX4 heartbeat periods, so the window holds at least one genuine heartbeat: a forged "disarmed" one
# between two real ones is overruled by the next; issue 17 measured one spoofed HEARTBEAT ending a hovering flight).
TAKEOVER_CONFIRM_S = 1.5


class Verdict(enum.Enum):
    LOST = "lost"                    # end the flight (exit 5)
    HEARTBEAT_GAP = "heartbeat gap"  # a warning, counted in the summary
    STALE = "stale"                  # hold the last command from now on
    FRESH = "fresh"                  # telemetry back: control again
    TAKEN_OVER = "taken over"        # the vehicle's failsafe or another client has it (exit 4)
    DEADLINES = "deadlines"          # real time: the control loop misses its slots (a warning)
    STARVED = "starved"              # real time: so many missed that the vehicle goes to PX4's Land (exit 6)
    HEARTBEAT_IGNORED = "heartbeat ignored"   # an impostor's, or an unconfirmed mode change (a warning)


@dataclass(frozen=True)
class Finding:
    verdict: Verdict
    text: str                        # the one line the app reports


@dataclass(frozen=True)
class LinkObservation:
    """What the app knows at one moment: times [s] on the app's monotonic clock, telemetry times [us]."""

    armed: bool
    last_rx_s: float                 # the last datagram from the vehicle
    last_tx_s: float                 # the last setpoint sent
    heartbeat_rx_s: float | None     # the vehicle's last HEARTBEAT, None before the first
    heartbeat_usec: int = -1         # telemetry time when that HEARTBEAT came (lockstep), -1 before
    odometry_usec: int = -1          # telemetry time of the last valid ODOMETRY, -1 before
    odometry_rx_s: float = -math.inf  # when it came
    imu_rx_s: float = -math.inf      # when the last valid HIGHRES_IMU came
    refusing: frozenset[str] = frozenset()   # kinds ("ODOMETRY", "HIGHRES_IMU") whose samples are being refused
    last_refusal: str = ""           # the estimator's last refusal, quoted with them


class LinkSupervisor:
    """The rules of the module docstring. `stale` (hold the last command) and `heartbeat_gaps` are read-only
    outcomes; everything else is the observation the caller passes in."""

    def __init__(self, lockstep: bool, held: str = "the last setpoint") -> None:
        """`held`: what a STALE hold keeps, for its line ("the last thrust, zero torques" in actuator mode)."""
        self.lockstep = lockstep
        self._held = held
        self._stale = False
        self._in_gap = False
        self._gaps = 0
        self._in_offboard = False
        self._contrary_since: float | None = None   # when heartbeats began to say "not OFFBOARD and armed"

    @property
    def stale(self) -> bool:
        return self._stale

    @property
    def heartbeat_gaps(self) -> int:
        return self._gaps

    # --- ages ------------------------------------------------------------------------------------------------------
    def heartbeat_age_s(self, now: float, obs: LinkObservation) -> float:
        if self.lockstep and obs.heartbeat_usec >= 0:
            return (obs.odometry_usec - obs.heartbeat_usec) * 1e-6
        return math.inf if obs.heartbeat_rx_s is None else now - obs.heartbeat_rx_s

    def silence_s(self, now: float, obs: LinkObservation) -> float:
        """Wall time without any datagram (lockstep: since the last setpoint still unanswered)."""
        if self.lockstep:
            return now - obs.last_tx_s if obs.last_tx_s > obs.last_rx_s else 0.0
        return now - obs.last_rx_s

    def telemetry_age_s(self, now: float, obs: LinkObservation) -> float:
        """Without a valid ODOMETRY, or (real time) HIGHRES_IMU, whichever is older."""
        if self.lockstep:
            return now - obs.last_tx_s if obs.last_tx_s > obs.odometry_rx_s else 0.0
        return now - min(obs.odometry_rx_s, obs.imu_rx_s)

    def hold_age_s(self, now: float, obs: LinkObservation) -> float:
        """ODOMETRY's age alone in real time (the estimator flies on ODOMETRY without HIGHRES_IMU)."""
        return self.telemetry_age_s(now, obs) if self.lockstep else now - obs.odometry_rx_s

    # --- rules -----------------------------------------------------------------------------------------------------
    def check(self, now: float, obs: LinkObservation) -> list[Finding]:
        """The timing rules at `now` [s, the clock of obs' times]; the findings in the order to act on them."""
        out: list[Finding] = []
        patient = not obs.armed and obs.odometry_usec < 0
        hb_age, silence = self.heartbeat_age_s(now, obs), self.silence_s(now, obs)
        if hb_age > (GROUND_SILENCE_S if patient else HEARTBEAT_LOST_S) and \
                silence > (GROUND_SILENCE_S if patient else SILENCE_LOST_S):
            out.append(Finding(Verdict.LOST, f"vehicle lost: no HEARTBEAT for {hb_age:.1f} s, no message for "
                                             f"{silence:.2f} s"))
        elif hb_age > HEARTBEAT_LOST_S and silence <= SILENCE_LOST_S and not self._in_gap:
            self._in_gap = True
            self._gaps += 1
            out.append(Finding(Verdict.HEARTBEAT_GAP, f"no HEARTBEAT for {hb_age:.1f} s, but telemetry still "
                                                      f"arrives: heartbeats lost on the link"))
        elif hb_age <= HEARTBEAT_LOST_S:
            self._in_gap = False
        age = self.telemetry_age_s(now, obs)
        if age > (GROUND_SILENCE_S if patient else TELEMETRY_LOST_S):
            out.append(Finding(Verdict.LOST, f"telemetry lost: no {self._missing(obs)} for {age:.2f} s"))
        age = self.hold_age_s(now, obs)
        if age > TELEMETRY_STALE_S and not self._stale:
            self._stale = True
            out.append(Finding(Verdict.STALE, f"telemetry stale: no {self._missing(obs, hold=True)} for "
                                              f"{age * 1e3:.0f} ms, holding {self._held}" if obs.armed else
                               f"no ODOMETRY for {age * 1e3:.0f} ms: waiting for the vehicle (disarmed)"))
        elif age <= TELEMETRY_STALE_S and self._stale:
            self._stale = False
            out.append(Finding(Verdict.FRESH, "telemetry back"))
        return out

    def _missing(self, obs: LinkObservation, hold: bool = False) -> str:
        """Which message the age is about, with the refusal when its samples are being refused."""
        imu_older = not (self.lockstep or hold or obs.odometry_rx_s <= obs.imu_rx_s)
        kind = "HIGHRES_IMU" if imu_older else "ODOMETRY"
        return f"valid {kind} ({obs.last_refusal})" if kind in obs.refusing else kind

    def on_heartbeat(self, t: float, controlling: bool, armed: bool, mode: Px4Mode | None, custom_mode: int,
                     phase: str) -> Finding | None:
        """The take-over rule, at each vehicle HEARTBEAT at flight time t [s] while `controlling` (take-off or
        trajectory, in `phase`). Once the vehicle has said OFFBOARD and armed, heartbeats saying otherwise for
        TAKEOVER_CONFIRM_S mean its failsafe or another client took over (a PX4 reports a mode change with its next
        1 Hz heartbeat, so until OFFBOARD has been seen nothing is inferred)."""
        if not controlling:
            return None
        if armed and mode is Px4Mode.OFFBOARD:
            self._in_offboard = True
            self._contrary_since = None
            return None
        if not self._in_offboard:
            return None
        if self._contrary_since is None:
            self._contrary_since = t
        if t - self._contrary_since < TAKEOVER_CONFIRM_S:
            return None
        left = mode.label if mode else f"custom mode {custom_mode:#x}"
        what = "disarmed" if not armed else f"left OFFBOARD for {left}"
        return Finding(Verdict.TAKEN_OVER, f"the vehicle {what} during the {phase}: its failsafe or another client "
                                           f"took over")


# One HEARTBEAT never changes the app's view of the vehicle's mode either (the armed state has the same rule in
# offboard.flight.core.sequencer.VehicleStatus): a new mode takes effect when the next heartbeat says it too. PX4 sends one at
# once on a change and then one a second, so a genuine change is seen within about a second (of the plant's clock:
# counting heartbeats rather than wall seconds keeps the rule right in a slow lockstep); a forged one between two
# genuine heartbeats never is.
HEARTBEAT_NOTICE_PERIOD_S = 1.0  # at most one line a second per kind of heartbeat set aside


class HeartbeatGate:
    """Which vehicle HEARTBEATs the app believes, and the mode they confirm (pure: ids, modes and times in).

    - `admit(target, sysid, compid, now)`: a HEARTBEAT with the vehicle's system id from another component claims
      the autopilot's identity without being it (a camera, a gimbal or a forger): ignored, counted in `impostors`.
      The source address is the transport's rule: the app's socket is connected to its latched partner, so the
      kernel drops other senders (mavlink_bridge.transport).
    - `mode(now, mode, custom_mode)`: the confirmed (mode, custom_mode) after a heartbeat saying (mode,
      custom_mode) at `now` [s]; a change that the next heartbeat does not repeat is ignored and counted in
      `unconfirmed`.
    Each returns, besides, a Finding to report (at most one a second per kind) or None, in `notice`.
    """

    def __init__(self) -> None:
        self.confirmed: tuple | None = None          # (Px4Mode | None, custom_mode)
        self._pending: tuple | None = None           # (mode key, first heard at [s]) of a change said once
        self.impostors = 0
        self.unconfirmed = 0
        self.notice: Finding | None = None
        self._noticed: dict[str, float] = {}

    def admit(self, target: tuple[int, int] | None, sysid: int, compid: int, now: float) -> bool:
        self.notice = None
        if target is None or (sysid, compid) == target:
            return True
        if sysid == target[0]:
            self.impostors += 1
            self._notice("impostor", now, f"ignored a HEARTBEAT from {sysid}/{compid}: the vehicle's autopilot is "
                                          f"{target[0]}/{target[1]} ({self.impostors} so far)")
        return False

    def mode(self, now: float, mode, custom_mode: int) -> tuple:
        self.notice = None
        key = (mode, custom_mode)
        pending, self._pending = self._pending, None
        if self.confirmed is None or (pending is not None and pending[0] == key):
            self.confirmed = key
        elif key != self.confirmed:
            self._pending = (key, now)              # the first word of a change: wait for the second
        if pending is not None and self.confirmed != pending[0]:     # a change that the next heartbeat overruled
            self.unconfirmed += 1
            label = pending[0][0].label if pending[0][0] else f"custom mode {pending[0][1]:#x}"
            self._notice("unconfirmed", now, f"one HEARTBEAT said mode {label}, the next did not: ignored "
                                             f"({self.unconfirmed} so far)")
        return self.confirmed

    def _notice(self, kind: str, now: float, text: str) -> None:
        if now - self._noticed.get(kind, -math.inf) >= HEARTBEAT_NOTICE_PERIOD_S:
            self._noticed[kind] = now
            self.notice = Finding(Verdict.HEARTBEAT_IGNORED, text)


# A real-time flight on a busy machine misses control slots; say so while it flies, not only in the summary.
DEADLINE_WINDOW_S = 0.5         # misses are counted per window of this long ...
DEADLINE_MISS_FRACTION = 0.1    # ... and warned about (once) when this share of a window's slots was missed
# Starvation (issue 28: at load 8-12 a real-time flight climbed to 31 m before the divergence guard's landing took
# effect, the guard's own Land command as late as the control it replaced). The app hands the vehicle to PX4's
# Land, which the vehicle flies on board whatever the app's CPU, once it has missed STARVED_FRACTION of the slots
# of the last STARVED_WINDOW_S: 100 slots at 250 Hz, 0.4 s of the last second flown on a held command. That is
# 20 times the 20 ms of delay direct actuator control no longer survives (docs/reliability.md) and well past the
# 300 ms stall a flight recovers from (the issue-17 case, 75 slots); a machine that loses more than that keeps
# losing it. Bounded: the rule acts at the first wake-up that brings the count to 100, i.e. after at most 100
# misses plus the slots of that one wake-up's stall.
STARVED_WINDOW_S = 1.0
STARVED_FRACTION = 0.4


class DeadlineWatch:
    """`observe(t, missed)` once per control-loop wake-up at `t` [s since the loop started], with the slots missed
    since the last one: a one-line warning the first time a window misses DEADLINE_MISS_FRACTION of its slots,
    so within 2 s of the start (from the second window on) a user learns the machine cannot keep the rate."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._window_end = DEADLINE_WINDOW_S
        self._missed = 0
        self.warned = False
        self.starved = False
        self.starved_limit = max(1, round(STARVED_FRACTION * STARVED_WINDOW_S / period_s))   # 100 at 250 Hz
        self._recent: deque[tuple[float, int]] = deque()      # (t, missed) of the last STARVED_WINDOW_S
        self._recent_sum = 0

    def _starvation(self, t: float, missed: int) -> Finding | None:
        """STARVED once the misses of the last STARVED_WINDOW_S reach `starved_limit` (the rule above)."""
        if missed:
            self._recent.append((t, missed))
            self._recent_sum += missed
        while self._recent and self._recent[0][0] <= t - STARVED_WINDOW_S:
            self._recent_sum -= self._recent.popleft()[1]
        if self.starved or self._recent_sum < self.starved_limit:
            return None
        self.starved = True
        slots = STARVED_WINDOW_S / self.period_s
        return Finding(Verdict.STARVED, f"starved of CPU: {self._recent_sum} of the last {slots:.0f} control slots "
                                        f"missed at t = {t:.1f} s: handing the vehicle to AUTO.LAND (fly in lockstep, "
                                        f"or with real-time priority, on a machine this busy)")

    def observe(self, t: float, missed: int) -> Finding | None:
        starved = self._starvation(t, missed)
        if starved is not None:
            return starved
        self._missed += missed
        if t < self._window_end or self.warned:
            return None
        slots = DEADLINE_WINDOW_S / self.period_s
        share, self._missed = self._missed / slots, 0
        self._window_end = (t // DEADLINE_WINDOW_S + 1) * DEADLINE_WINDOW_S
        if share < DEADLINE_MISS_FRACTION:
            return None
        self.warned = True
        return Finding(Verdict.DEADLINES, f"missing control deadlines: {share:.0%} of the slots at t = {t:.1f} s; "
                                          f"the machine is too busy for {1 / self.period_s:g} Hz in real time: fly "
                                          f"in lockstep (--lockstep) or give both processes real-time priority "
                                          f"(sitl-plant --rt-priority, chrt)")
