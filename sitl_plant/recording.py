"""The plant's ground-truth logger: one vehicle of a `Plant` into its part of the flight's recording.

The names, the `Channel` tables, the row buffer and the sends both processes share are in
`sitl_plant.vehicle.recording` (the offboard app imports that, never this module's physics);
docs/recording.md has the table of every entity path.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import rerun as rr

from mavlink_bridge.files import replace_checked
from sitl_plant.core import PlantHook
from sitl_plant.model import O_D2, O_THRUST, Plant
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording import (DEFAULT_PLANT_RATE_HZ, PLANT_BATTERY, PLANT_EVENTS, PLANT_PX4_PARAMETERS,
                                          PLANT_WIDTH, SIM_TIMELINE, WALL_TIMELINE, Decimator, RowBuffer, Send,
                                          log_event, log_plant_statics, log_series_names, open_stream, plant_sends,
                                          px4_parameters_markdown, send_scalar, time_columns)
from sitl_plant.vehicle.recording_plan import RecordingError, staging_path


def fill_plant_row(r: np.ndarray, plant: Plant, i: int = 0) -> None:
    """Vehicle i of `plant` now into a PLANT_CHANNELS row: three copies, because the row follows the plant's
    layouts (state p, v, q, Omega, u; then the command; then thrust, torque, d1, d2 as in `Plant.outputs`)."""
    r[0:17] = plant.x[i]
    r[17:21] = plant.u_cmd_rad_s[i]
    r[21:31] = plant.outputs()[i, O_THRUST:O_D2 + 3]



# --- the plant's logger ----------------------------------------------------------------------------------------
class PlantRecorder(PlantHook):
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
        self._staged: tuple[Path, Path] | None = None   # (written, replaced at the end): see `open`
        log_plant_statics(rec, params, nominal)

    @classmethod
    def open(cls, path: str | os.PathLike | None, recording_id: str, params: VehicleParams, *,
             connect_url: str | None = None, **kwargs) -> "PlantRecorder":
        """Open the plant's part of recording `recording_id` (the `sitl-plant --log/--recording-id` flags).

        An existing file at `path` is never written into: the part goes to `staging_path(path)` and replaces it in
        `close(keep=True)` only. A new file is written in place, so that a killed plant leaves its partial part
        where the app looks for it (offboard.logs.recorder.part_state)."""
        target = None if path is None else Path(path)
        staged = target is not None and target.exists()
        written = staging_path(target) if staged else target
        recorder = cls(open_stream(recording_id, written, connect_url), params, **kwargs)
        recorder.label = f"--log {path}" if path is not None else "--connect"
        recorder._staged = (written, target) if staged else None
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

    def on_parameters(self, t: float, values: dict[str, float], int_names: frozenset[str]) -> None:
        """The PX4 parameters at an arming, as a TextDocument at that time (the ULog export's parameters)."""
        self.rec.set_time(SIM_TIMELINE, duration=t)
        self.rec.set_time(WALL_TIMELINE, timestamp=time.time())
        self.rec.log(PLANT_PX4_PARAMETERS, rr.TextDocument(px4_parameters_markdown(values, int_names),
                                                           media_type="text/markdown"))

    def _sends(self, sim_s: np.ndarray, wall_s: np.ndarray, values: np.ndarray) -> list[Send]:
        index = time_columns(sim_s, wall_s)
        sends = plant_sends(self.rec, index, values[:, :PLANT_WIDTH])
        if self._battery is not None:
            sends.append(lambda: send_scalar(self.rec, PLANT_BATTERY.path, index, values[:, PLANT_WIDTH:]))
        return sends

    def flush(self) -> None:
        """Send every buffered row now."""
        self._buf.drain(self._sends)

    def close(self, keep: bool = True) -> None:
        """Flush, write the footer and close the file; the part is then complete. A part written beside an
        existing file replaces it when `keep` (the plant served), and is deleted otherwise or on an error."""
        staged, ok = self._staged, False
        try:
            self.flush()
            self.rec.flush()
            self.rec.disconnect()
            if staged is not None and keep:
                replace_checked(*staged, "--log")
            ok = True
        except (RuntimeError, OSError) as exc:   # rerun's writer stopped (a full disk, the file gone), or the rename
            raise RecordingError(f"{self.label}: the plant's part could not be written: {exc} (disk full?)") from None
        finally:
            if not ok:
                self.rec.disconnect()
            if staged is not None and not (ok and keep):
                Path(staged[0]).unlink(missing_ok=True)
