"""One control step of the offboard app, without I/O: estimate in, the setpoint message to send out.

`ControlStep` owns what a step touches: the controller, the divergence guard, the setpoint encoder, the reference
(take-off + trajectory), the tracking log and the controller's dt bookkeeping. Its one entry point is
`step(kind, t, time_usec, est, on_ground, stale)`; `offboard.flight.app` reaches it through one entry of its own
(`_Flight.control_tick`, from the lockstep receive path, the lockstep task and the fixed-rate loop alike), sends
what it returns and acts on its verdicts (a phase entered, the guard tripped, the controller failed).
`offboard.flight.warm_up` runs every kernel of a step once.

The three clocks of a flight, each named once here, all in seconds:
- flight time `t`: the telemetry sample's time in lockstep (the plant's simulated time), the monotonic clock in
  real time; what the app's waits and the recording are stamped with;
- control time `t_control = t - t_control0`: since the controller took over (the first CONTROL step); the
  reference, the plan's phases, the guard and the tracking log run on it;
- controller time `t_controller = t_control - held`: control time less what was not integrated (steps held on
  stale telemetry, the excess of gaps longer than CONTROL_DT_MAX_S); what `Controller.update` is given.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, Reference, Trajectory
from offboard.flight.core.flight_types import LoopStats
from offboard.flight.core.guard import LAMBDA_SIGNALS, DivergenceGuard, GuardLimits
from offboard.flight.core.sequencer import FlightPlan, Phase, SetpointKind
from offboard.flight.core.setpoints import NonFiniteCommand, SetpointEncoder, SetpointMode
from offboard.flight.core.summary import TrackLog
from sitl_plant.vehicle.params import VehicleParams

# The longest time one controller update integrates: a longer gap between two updates (the process was not
# scheduled) counts as one control period, as PX4's loops bound their dt (mc_rate_control: dt constrained to
# 20 ms). Why, with the measurements: docs/offboard-app.md, "Failures and the shutdown".
CONTROL_DT_MAX_S = 0.02


@dataclass
class StepResult:
    """What one step asks of the app: send `msg`; then report `phase` (entered now), stop for `diverged` or
    `failed` (one line each). `cmd` / `ref` are set when the controller ran (for the logging hook)."""

    msg: object
    cmd: Command | None = None
    ref: Reference | None = None
    phase: Phase | None = None
    diverged: str | None = None
    failed: str | None = None


class ControlStep:
    """The control step of one flight (module docstring). `start(reference, plan)` once the take-off is known."""

    def __init__(self, controller: Controller, nominal: VehicleParams, mode: SetpointMode, rate_hz: float,
                 guard: GuardLimits = GuardLimits(), *, target: tuple[int, int] = (1, 1), lockstep: bool = False,
                 stats: LoopStats | None = None) -> None:
        self.controller = controller
        self.encoder = SetpointEncoder(mode, nominal, target_system=target[0], target_component=target[1])
        self.stats = stats if stats is not None else LoopStats()
        self.period_s = 1.0 / rate_hz
        self.lockstep = lockstep
        # On the body-rate path the vehicle's rate loop makes the torque, so lambda_hat_2 is not watched there
        # (offboard.flight.core.guard) and the controller is told its torque is not applied.
        actuator = mode is SetpointMode.ACTUATOR
        self.guard = DivergenceGuard(guard, LAMBDA_SIGNALS if actuator else ("lambda_hat_1",))
        controller.set_torque_applied(actuator)
        self.reference: Trajectory | None = None
        self.plan: FlightPlan | None = None
        self.track: TrackLog | None = None
        self.phase: Phase | None = None
        self.t_control0: float | None = None     # flight time at which the controller took over
        self._held: bool | None = None            # the ground hold last set
        self._held_s = 0.0                        # controller time not integrated (holds, long gaps)
        self._t_control_updated = 0.0             # control time of the last update
        self._hold_gap = False                    # steps were held since that update

    def start(self, reference: Trajectory, plan: FlightPlan) -> None:
        self.reference, self.plan = reference, plan
        self.track = TrackLog([(plan.takeoff_s, plan.controlled_s)], self.period_s)

    def step(self, kind: SetpointKind, t: float, time_usec: int, est: Estimate, on_ground: bool,
             stale: bool) -> StepResult:
        """The setpoint of `kind` at flight time t [s], echoing telemetry time `time_usec`."""
        if kind is SetpointKind.CONTROL:
            return self._control(t, time_usec, est, on_ground, stale)
        if kind is SetpointKind.IDLE:
            return StepResult(self.encoder.idle(time_usec))
        return StepResult(self.encoder.repeat(time_usec))   # HOLD: the last command sent, re-stamped

    def _control(self, t: float, time_usec: int, est: Estimate, on_ground: bool, stale: bool) -> StepResult:
        if self.t_control0 is None:
            self.t_control0 = t
            self.controller.reset(1, 0.0, est, self.reference.sample(0.0))
            self.guard.reset()
        if on_ground != self._held:
            self._held = on_ground                      # integrators held while resting (AdaptiveMrise)
            self.controller.set_ground_hold(np.array([on_ground]))
        t_control = t - self.t_control0
        phase = self.plan.phase_after_arming(t_control)
        entered = None
        if phase is not self.phase and phase is not Phase.DONE:
            self.phase = entered = phase
        if stale and not self.lockstep:
            self.stats.stale_steps += 1
            self._hold_gap = True
            return StepResult(self.encoder.hold(time_usec), phase=entered)
        ref = self.reference.sample(t_control)
        diverged = self.guard.check(t_control, est, ref, self.controller.lambda_hat)
        if diverged is not None:                        # the shutdown lands; until then the last command holds
            return StepResult(self.encoder.repeat(time_usec), phase=entered, diverged=diverged)
        try:
            cmd = self.controller.update(self._controller_time(t_control), est, ref)
            msg = self.encoder.command(cmd, time_usec)
        except Exception as exc:                        # noqa: BLE001 (a plugin may raise anything: the app lands)
            what = (f"non-finite command: {exc}" if isinstance(exc, NonFiniteCommand)
                    else f"{type(exc).__name__}: {exc}")
            return StepResult(self.encoder.repeat(time_usec), phase=entered,
                              failed=f"controller {self.controller.name} failed at t = {t_control:.3f} s: {what}")
        self.track.record(t_control, est, ref, cmd)
        return StepResult(msg, cmd, ref, entered)

    def _controller_time(self, t_control: float) -> float:
        """The controller's clock: controller time less the time held on stale telemetry and the excess of every
        gap longer than CONTROL_DT_MAX_S, so such a gap integrates as one control period (docs/offboard-app.md,
        "Failures and the shutdown"). The reference keeps real time."""
        gap = t_control - self._t_control_updated
        if self._hold_gap or gap > CONTROL_DT_MAX_S:
            self.stats.long_gaps += not self._hold_gap
            self._held_s += max(0.0, gap - self.period_s)
            self._hold_gap = False
        self._t_control_updated = t_control
        return t_control - self._held_s
