"""The numba warm-up of a MAVLink flight: every per-step call run once on throw-away inputs before anything is sent.

The first call of a numba kernel loads it from its cache or, on a fresh machine, compiles it (seconds); in the first
control step that would stall a lockstep plant past its timeout (docs/lockstep.md 6). `offboard.flight.app.fly`
runs `warm_up` inside `jit.compiling`, which says so on stderr when a kernel has no cache entry.
"""
from __future__ import annotations

from types import ModuleType

from mavlink_bridge import mavlink, messages
from offboard.flight.core.control_step import ControlStep
from offboard.controllers import filters, metrics
from offboard.flight.core import estimator
from offboard.flight.core.estimator import Estimator
from offboard.flight.core.flight_types import FlightSetup
from offboard.flight.core.sequencer import FlightPlan, SetpointKind
from sitl_plant.vehicle import jit, rotations


def kernel_modules(setup: FlightSetup) -> tuple[ModuleType, ...]:
    """The modules whose numba kernels `warm_up` compiles: the controller's and the estimator's path."""
    return (jit.module_of(setup.controller), *SHARED_KERNEL_MODULES)


SHARED_KERNEL_MODULES = (estimator, filters, metrics, rotations)


def warm_up(setup: FlightSetup) -> None:
    """Run every per-step call of a flight once on throw-away inputs: estimator (both ODOMETRY velocity frames, the
    gyro derivative), control step (controller with the ground hold on and off, guard, signals, setpoint encoder,
    tracking metrics). The first call of a numba kernel loads it from its cache (0.2 s for the adaptive MRISE) or,
    on a fresh machine, compiles it (seconds); in the first control step that would stall a lockstep plant past its
    timeout (docs/lockstep.md 6). The controller is reset when it takes over, so nothing of this reaches the
    flight."""
    dt, g = 1.0 / setup.rate_hz, setup.nominal.gravity_m_s2
    scratch = Estimator(g)
    for k, child in ((1, mavlink.MAV_FRAME_LOCAL_NED), (2, mavlink.MAV_FRAME_BODY_FRD)):
        usec = round(k * dt * 1e6)
        scratch.on_highres_imu(messages.highres_imu(time_usec=usec, acc_frd=(0.0, 0.0, -g),
                                                      gyro_frd=(0.0, 0.0, 0.0)), 0.0)
        scratch.on_odometry(messages.odometry(time_usec=usec, position_ned=(0.0, 0.0, 0.0),
                                                q_ned_frd=(1.0, 0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
                                                rates_frd=(0.0, 0.0, 0.0), child_frame_id=child), 0.0)
    est = scratch.estimate
    step = ControlStep(setup.controller, setup.nominal, setup.mode, setup.rate_hz, setup.guard)
    step.start(setup.trajectory, FlightPlan(takeoff_s=0.0, track_s=1.0))
    for k, on_ground in ((1, True), (2, False)):
        step.step(SetpointKind.CONTROL, k * dt, k, est, on_ground, stale=False)
    setup.controller.signals()
    step.step(SetpointKind.HOLD, 3 * dt, 3, est, False, stale=False)
    step.step(SetpointKind.IDLE, 4 * dt, 4, est, False, stale=False)
