"""The plant's numba warm-up: one tiny step of every kernel the process runs, before its first HEARTBEAT.

Each kernel is compiled (about 25 s on a fresh checkout) or loaded from numba's cache (tens of ms) here instead of
stalling the event loop under a client's first setpoint. `PlantServer.open` runs it inside `jit.compiling`, which
says so on stderr when a kernel has no cache entry (docs/performance.md, "Cold start").
"""
from __future__ import annotations

from mavlink_bridge import messages
from mavlink_bridge.codec import mavlink as M
from sitl_plant import commander, model, onboard, sensors, setpoints, telemetry
from sitl_plant.battery import Battery
from sitl_plant.core import NO_SETPOINT, VehicleCore
from sitl_plant.model import IDX_Q, IDX_W, Plant, resting_state
from sitl_plant.onboard import IDLE
from sitl_plant.sensors import Sensors
from sitl_plant.vehicle import mixer, px4_control, rotations

# The modules whose numba kernels `warm_up` compiles (bench/bench_compile.py lists them per kernel).
KERNEL_MODULES = (model, onboard, sensors, px4_control, mixer, rotations)


def warm_up(core: VehicleCore, battery: Battery) -> None:
    """One tiny step of every numba kernel this process runs, on scratch objects: the model (step, outputs,
    set_state), the on-board loops in every mode (the mixer's `mix_one` is compiled into them), the sensors,
    the setpoint decoders and every telemetry builder. Each kernel is compiled (about 25 s on a fresh
    checkout) or loaded from numba's cache (a few tens of ms) here, before the first HEARTBEAT, instead of
    stalling the event loop under a client's first setpoint. The vehicle, its sensors' random streams and the
    links are not touched, so lockstep runs stay identical."""
    cfg = core.config
    plant = Plant(core.params, dt=cfg.physics.dt_s, disturbance=cfg.disturbance, x0=resting_state(1))
    loops = core.new_onboard()
    decoded = [setpoints.attitude_target(M.MAVLink_set_attitude_target_message(0, 1, 1, mask, [1, 0, 0, 0],
                                                                               0.0, 0.0, 0.0, 0.5))
               for mask in (messages.ATTITUDE_MASK_RATES_THRUST, 7)]
    decoded += [setpoints.position_target(M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), plant.x[0, IDX_Q])
        for frame, mask in ((M.MAV_FRAME_LOCAL_NED, 0x9F8), (M.MAV_FRAME_BODY_NED, 0x9C7))]   # p / v + yaw
    decoded.append(setpoints.actuator_target(M.MAVLink_set_actuator_control_target_message(
        0, 0, 1, 1, [0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0])))
    plans = [(IDLE, NO_SETPOINT)] + [(sp.control_mode, sp.values) for sp in decoded]
    for landed in (True, False):
        for mode, sp in plans:
            u = loops.update(mode, sp, plant.x[0], landed, core.tick_s)
            plant.step(u, core.steps_per_tick)
    plant.wrench()
    imu = Sensors(cfg.imu, 0)
    x = plant.x[0]
    snap = telemetry.Snapshot(plant.t, x, commander.Commander(), cfg.home,
                              lambda: imu.sample(plant.t, plant.specific_force_flu()[0], x[IDX_W], x[IDX_Q],
                                                     cfg.home.alt_amsl_m + x[2]),
                              loops.attitude_sp, lambda: 0, 0,
                              battery=battery.state())     # only read: the vehicle's battery is untouched
    for build in telemetry.BUILDERS.values():
        build(snap)
    plant.set_state(resting_state(1))
