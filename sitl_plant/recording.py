"""The plant's ground-truth logger: one vehicle of a `Plant` into its part of the flight's recording.

The names, the `Channel` tables, the row buffer and the sends both processes share are in
`sitl_plant.vehicle.recording` (the offboard app imports that, never this module's physics);
docs/recording.md has the table of every entity path.
"""
from __future__ import annotations

import os

import numpy as np
import rerun as rr

from sitl_plant.model import O_D2, O_THRUST, Plant
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording import (DEFAULT_PLANT_RATE_HZ, PLANT_BATTERY, PLANT_EVENTS, PLANT_WIDTH, Decimator,
                                          RowBuffer, Send, log_event, log_plant_statics, log_series_names,
                                          open_stream, plant_sends, send_scalar, time_columns)
from sitl_plant.vehicle.recording_plan import RecordingError


def fill_plant_row(r: np.ndarray, plant: Plant, i: int = 0) -> None:
    """Vehicle i of `plant` now into a PLANT_CHANNELS row: three copies, because the row follows the plant's
    layouts (state p, v, q, Omega, u; then the command; then thrust, torque, d1, d2 as in `Plant.outputs`)."""
    r[0:17] = plant.x[i]
    r[17:21] = plant.u_cmd_rad_s[i]
    r[21:31] = plant.outputs()[i, O_THRUST:O_D2 + 3]



# --- the plant's logger ----------------------------------------------------------------------------------------
class PlantRecorder:
    """Ground truth of one vehicle of a `Plant`, rows at `rate_hz` of simulated time, for the server's hook.

    `on_step(t, plant)` after every advance of the plant (extra calls inside one period are skipped),
    `on_event(t, text)` for mode / arming / failsafe changes, `close()` once in the shutdown path (a killed
    process loses at most its unflushed rows: FLUSH_ROWS or FLUSH_WALL_S).
    """

    def __init__(self, rec: rr.RecordingStream, params: VehicleParams, *, rate_hz: float = DEFAULT_PLANT_RATE_HZ,
                 vehicle: int = 0, nominal: VehicleParams | None = None) -> None:
        self._decimator = Decimator(rate_hz)
        self.rec = rec
        self._vehicle = vehicle
        self._buf = RowBuffer(PLANT_WIDTH + PLANT_BATTERY.width)     # battery columns NaN until attached
        self._battery = None
        self.label = "the plant's part"        # for messages: `open` names the file
        log_plant_statics(rec, params, nominal)

    @classmethod
    def open(cls, path: str | os.PathLike | None, recording_id: str, params: VehicleParams, *,
             connect_url: str | None = None, **kwargs) -> "PlantRecorder":
        """Open the plant's part of recording `recording_id` (the `sitl-plant --log/--recording-id` flags)."""
        recorder = cls(open_stream(recording_id, path, connect_url), params, **kwargs)
        recorder.label = f"--log {path}" if path is not None else "--connect"
        return recorder

    def attach_battery(self, battery) -> None:
        """Record `battery` (a sitl_plant.battery.Battery, advanced before this hook) under plant/battery."""
        self._battery = battery
        log_series_names(self.rec, (PLANT_BATTERY,))

    def on_step(self, t: float, plant: Plant) -> None:
        if not self._decimator.due(t):
            return
        row = self._buf.row(t)
        fill_plant_row(row, plant, self._vehicle)
        if self._battery is not None:
            b = self._battery.state()
            row[PLANT_WIDTH:] = (b.voltage_v, b.current_a, b.used_mah, b.remaining)
        self._buf.step(self._sends)

    def on_event(self, t: float, text: str, level: str = "INFO") -> None:
        log_event(self.rec, PLANT_EVENTS, t, text, level)

    def _sends(self, sim_s: np.ndarray, wall_s: np.ndarray, values: np.ndarray) -> list[Send]:
        index = time_columns(sim_s, wall_s)
        sends = plant_sends(self.rec, index, values[:, :PLANT_WIDTH])
        if self._battery is not None:
            sends.append(lambda: send_scalar(self.rec, PLANT_BATTERY.path, index, values[:, PLANT_WIDTH:]))
        return sends

    def flush(self) -> None:
        """Send every buffered row now."""
        self._buf.drain(self._sends)

    def close(self) -> None:
        """Flush, write the footer and close the file; the part is then complete."""
        self.flush()
        try:
            self.rec.flush()
        except RuntimeError as exc:        # rerun's file writer has stopped: the disk filled up, or the file went
            raise RecordingError(f"{self.label}: the plant's part could not be written: {exc} (disk full?)") from None
        finally:
            self.rec.disconnect()
