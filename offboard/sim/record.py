"""An in-process run (`offboard simulate --log`) as a rerun recording with the entity paths of a MAVLink flight.

The plant's wrench is re-evaluated by a `sitl_plant.model.Plant` at each logged time: this is why it lives in
`offboard.sim` (with `offboard.analysis`, the only part of offboard that imports plant physics).
"""
from __future__ import annotations

import os
import uuid
from typing import TYPE_CHECKING

import numpy as np

from offboard.controllers.base import Trajectory
from offboard.logs.blueprint import default_blueprint
from offboard.logs.recorder import (REF_WIDTH, command_sends, log_desired_path, log_desired_styles, log_marker,
                                    reference_sends, run_sends, sample_path, spawn_viewer)
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording import (COMMAND_CHANNELS, LANDING, PLANT_WIDTH, REFERENCE_CHANNELS, TAKEOFF,
                                          RecordingError, controller_channels, layout, log_plant_statics,
                                          log_series_names, open_stream, plant_sends, scalar_sends, time_columns)

if TYPE_CHECKING:
    from offboard.sim.simulate import SimResult
    from sitl_plant.disturbances import Disturbance


def _plant_block(result: SimResult, vehicle: int, true_params: VehicleParams,
                 disturbance: Disturbance | None) -> np.ndarray:
    """PLANT_CHANNELS rows of a SimResult: its states, with the wrench re-evaluated by a Plant at each time."""
    from sitl_plant.model import Plant
    from sitl_plant.recording import fill_plant_row
    plant = Plant(true_params, disturbance=disturbance)
    x, u = result.x[:, vehicle], result.u_cmd_rad_s[:, vehicle]
    lo, hi = true_params.motor_speed_min_rad_s, true_params.motor_speed_max_rad_s
    v = np.empty((len(result.t), PLANT_WIDTH))
    for k, t in enumerate(result.t):
        plant.set_state(x[k], float(t))
        fill_plant_row(v[k], plant)
        if k:   # the command held over the step that ended at t, as the live plant logs it
            v[k, 17:21] = np.clip(u[k - 1], lo, hi)
    return v


def _reference_block(trajectory: Trajectory, ts: np.ndarray) -> np.ndarray:
    v = np.empty((len(ts), REF_WIDTH))
    for k, t in enumerate(ts):
        ref = trajectory.sample(float(t))
        v[k, 0:15] = np.concatenate((ref.p_enu, ref.v_enu, ref.a_enu, ref.jerk_enu, ref.snap_enu))
        v[k, 15:18] = ref.yaw, ref.yaw_rate, ref.yaw_acc
    return v


def _command_block(result: SimResult, i: int) -> np.ndarray:
    return np.column_stack((result.thrust_n[:, i], result.torque_flu_nm[:, i], result.u_cmd_rad_s[:, i],
                            result.saturated[:, i], result.q_sp[:, i], result.rates_sp[:, i]))


def log_sim_result(result: SimResult, trajectory: Trajectory, true_params: VehicleParams, *,
                   log_path: str | os.PathLike | None = None, spawn: bool = False,
                   disturbance: Disturbance | None = None, nominal: VehicleParams | None = None,
                   vehicle: int = 0, viewer_port: int = 9876) -> str:
    """Log vehicle `vehicle` of an in-process run with the entity paths of a MAVLink flight; its recording id.

    Plant truth, reference, command and controller signals are logged (no estimate or link: simulate() keeps
    neither), at the control rate (signals at their own rate), on `sim_time` only.
    """
    if not 0 <= vehicle < result.x.shape[1]:
        raise RecordingError(f"vehicle: expected 0..{result.x.shape[1] - 1}, got {vehicle}")
    if len(result.t) == 0:
        raise RecordingError("--log: the run kept no time series (simulate(record_every=0))")
    recording_id = uuid.uuid4().hex
    url = spawn_viewer(viewer_port) if spawn else None
    rec = open_stream(recording_id, log_path, url, default_blueprint())
    log_plant_statics(rec, true_params, nominal)
    log_desired_styles(rec)
    log_series_names(rec, REFERENCE_CHANNELS + COMMAND_CHANNELS)
    log_desired_path(rec, sample_path(trajectory, float(result.t[-1])))
    index = time_columns(result.t)
    plant = _plant_block(result, vehicle, true_params, disturbance)
    run_sends(plant_sends(rec, index, plant) + reference_sends(rec, index, _reference_block(trajectory, result.t))
         + command_sends(rec, index, _command_block(result, vehicle)))
    if result.signals:
        channels = controller_channels({key: value[0] for key, value in result.signals.items()})
        log_series_names(rec, channels)
        block = np.column_stack([np.reshape(a[:, vehicle], (len(result.signals_t), -1))
                                 for a in result.signals.values()]).astype(float)
        run_sends(scalar_sends(rec, channels, layout(channels), time_columns(result.signals_t), block))
    log_marker(rec, TAKEOFF, float(result.t[0]), plant[0, 0:3], "take-off")
    log_marker(rec, LANDING, float(result.t[-1]), plant[-1, 0:3], "landing")
    rec.flush()
    rec.disconnect()
    return recording_id
