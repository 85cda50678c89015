"""Rerun recording of a flight, app side: the logging hook of the offboard app and the sends it shares with
`offboard.sim.record` (an in-process run logged with the same entity paths).

Every name (entity paths, channels, timelines), the row buffer and the plant's logger are in
`sitl_plant.vehicle.recording`, because the plant never imports offboard; docs/recording.md has the one table of every
entity path. This module fills and sends the app's rows.

A MAVLink flight writes two parts with one recording id: the app's `<log>.app.rrd` (this module) and the
plant's `<log>.plant.rrd` (`sitl-plant --log ... --recording-id ...`, see `FlightRecorder.plant_args`; the names
are `sitl_plant.vehicle.recording_plan.RecordingPlan`'s, which a caller can fix before importing this module).
`FlightRecorder.close()` merges them into `<log>` with `rerun rrd merge`, which also accepts a plant part whose
writer was killed (no footer, possibly a truncated last message): the merged file is always complete, and the
summary says what the plant part was. `--spawn` streams both processes to one live viewer instead of (or as
well as) the file.
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from mavlink_bridge.files import replace_checked
from offboard.controllers.base import Command, Controller, Estimate, Reference, Trajectory
from offboard.logs.blueprint import default_blueprint
from offboard.logs.rrd import merge_parts, part_state, rerun_binary
from sitl_plant.vehicle.recording import (APP_CHANNELS, APP_EVENTS, COMMAND_CHANNELS, DESIRED, DESIRED_PATH,
                                          ESTIMATE_AXES, ESTIMATE_CHANNELS, ESTIMATE_EULER, ESTIMATE_POSE, LANDING,
                                          LINK_RATES, PATH_RATE_HZ, REFERENCE_CHANNELS, SIM_TIMELINE, STATUSTEXT,
                                          TAKEOFF, Decimator, RecordingError, RowBuffer, Send, columns_send, layout,
                                          link_channels, log_event, log_series_names, open_stream, pose_send,
                                          scalar_sends, send_scalar, signal_channels, signal_widths, time_columns)
from sitl_plant.vehicle.recording_plan import RecordingPlan
from sitl_plant.vehicle.rotations import euler_zyx

# --- sends per group (shared by the live hook and SimResult logging) --------------------------------------------
_EST_SLICES, _REF_SLICES, _CMD_SLICES = layout(ESTIMATE_CHANNELS), layout(REFERENCE_CHANNELS), layout(COMMAND_CHANNELS)
EST_WIDTH, REF_WIDTH, CMD_WIDTH = (sum(ch.width for ch in group)
                                   for group in (ESTIMATE_CHANNELS, REFERENCE_CHANNELS, COMMAND_CHANNELS))
# The app's row: the estimate, the reference, the command (APP_CHANNELS in that order), then the controller's
# signals, then the link statistics.
_EST, _REF, _CMD = (slice(0, EST_WIDTH), slice(EST_WIDTH, EST_WIDTH + REF_WIDTH),
                    slice(EST_WIDTH + REF_WIDTH, EST_WIDTH + REF_WIDTH + CMD_WIDTH))
_SIG = _CMD.stop


def estimate_sends(rec: rr.RecordingStream, index: list, v: np.ndarray) -> list[Send]:
    p, q = v[:, 0:3], v[:, 9:13]
    return scalar_sends(rec, ESTIMATE_CHANNELS, _EST_SLICES, index, v) + [
        lambda: send_scalar(rec, ESTIMATE_EULER.path, index, euler_zyx(q)),
        pose_send(rec, ESTIMATE_POSE, index, p, q)]


def reference_sends(rec: rr.RecordingStream, index: list, v: np.ndarray) -> list[Send]:
    return scalar_sends(rec, REFERENCE_CHANNELS, _REF_SLICES, index, v) + [
        columns_send(rec, DESIRED, index, lambda: rr.Points3D.columns(positions=v[:, 0:3]))]


def command_sends(rec: rr.RecordingStream, index: list, v: np.ndarray) -> list[Send]:
    return scalar_sends(rec, COMMAND_CHANNELS, _CMD_SLICES, index, v)


def run_sends(sends: list[Send]) -> None:
    """Log each prepared send, in order (the recorder's and `offboard.sim.record`'s batches)."""
    for send in sends:
        send()


def log_desired_styles(rec: rr.RecordingStream) -> None:
    rec.log(DESIRED, rr.Points3D.from_fields(radii=0.012, colors=[(210, 210, 210)]), static=True)


def log_desired_path(rec: rr.RecordingStream, p_enu: np.ndarray) -> None:
    rec.log(DESIRED_PATH, rr.LineStrips3D([p_enu], radii=0.008, colors=[(210, 210, 210)]), static=True)


def log_marker(rec: rr.RecordingStream, path: str, t: float, p_enu: np.ndarray, label: str) -> None:
    rec.set_time(SIM_TIMELINE, duration=t)
    rec.log(path, rr.Points3D([p_enu], radii=0.06, labels=[label], colors=[(0, 160, 60)]))


def sample_path(trajectory: Trajectory, duration_s: float, rate_hz: float = PATH_RATE_HZ) -> np.ndarray:
    """(M, 3) positions of `trajectory` over [0, duration_s] [m]."""
    ts = np.linspace(0.0, duration_s, max(2, int(duration_s * rate_hz) + 1))
    return np.array([trajectory.sample(float(t)).p_enu for t in ts])


# --- the logging hook of a MAVLink flight ----------------------------------------------------------------------
LinkStats = Mapping[str, float] | Callable[[], Mapping[str, float]]


def _rates(sim_s: np.ndarray, counts: np.ndarray, last: tuple[float, float] | None) -> np.ndarray:
    """Messages per simulated second between consecutive rows (the first row against `last` (t, count))."""
    t = np.concatenate(([last[0]], sim_s)) if last else sim_s
    c = np.concatenate(([last[1]], counts)) if last else counts
    dt = np.diff(t)
    r = np.divide(np.diff(c), dt, out=np.full(len(dt), np.nan), where=dt > 0)
    return r if last else np.concatenate(([np.nan], r))


@dataclass(frozen=True)
class RecordingSummary:
    """What a flight's recording holds; `line()` is what the app prints."""

    path: Path | None
    recording_id: str
    app_rows: int
    plant_part: str      # complete | partial: ... | missing | not requested

    def line(self) -> str:
        where = self.path if self.path else "live viewer only"
        if self.plant_part.startswith("nothing flew"):
            return f"recording {self.recording_id} not written: {self.plant_part}"
        return (f"recording {self.recording_id}: {where} ({self.app_rows} control steps; plant part "
                f"{self.plant_part})")


def spawn_viewer(port: int) -> str:
    """Start a native viewer listening on `port`; its gRPC URL, for this process and the plant's `--connect`."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RecordingError("--spawn: no display (DISPLAY / WAYLAND_DISPLAY unset); use --log FILE.rrd")
    rr.spawn(port=port, connect=False, hide_welcome_screen=True, executable_path=str(rerun_binary()))
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _signal_source(controller: Controller) -> tuple[Callable[[np.ndarray], None] | None, int,
                                                  dict[str, tuple[int, int, bool]], Mapping[str, np.ndarray] | None]:
    """Where the hook's controller signals come from: (the controller's `signal_row` or None, the row width, key
    -> (start, stop, 0/1 flag) in that row, the signals() called to find out or None). The raw row (see
    `Controller`) when the controller declares one (`signal_layout()`): one copy per step instead of signals()'s
    20 arrays and their 20 copies (15-25 us per step); else signals()'s arrays one after the other."""
    raw = controller.signal_layout()
    if raw is not None:
        width, cols = raw
        return controller.signal_row, width, cols, None
    sig = controller.signals()
    start, cols = 0, {}
    for key, n in signal_widths(sig).items():
        cols[key], start = (start, start + n, np.asarray(sig[key]).dtype == np.bool_), start + n
    return None, start, cols, sig


class FlightRecorder:
    """The offboard app's logging hook: one recording per flight, the app's half of it.

    `on_tick` once per control step (vehicle 0 of batch-first arrays, N = 1) with the time `t` of the telemetry
    sample the step used (plant simulated time, so both parts share one `sim_time`); with `rate_hz` only the
    first step of each 1 / rate_hz of simulated time is logged (as the plant's `--log-rate`). `on_event` /
    `on_statustext` for text, `close()` once in the shutdown path (after the plant process has exited, so its
    part is complete). Rows are buffered and sent every FLUSH_ROWS rows or FLUSH_WALL_S of wall time.
    """

    def __init__(self, log_path: str | os.PathLike | None = None, *, spawn: bool = False,
                 recording_id: str | None = None, desired_path_enu: np.ndarray | None = None,
                 rate_hz: float | None = None, viewer_port: int = 9876) -> None:
        plan = RecordingPlan.make(log_path, recording_id=recording_id, rate_hz=rate_hz)
        if spawn:
            plan = dataclasses.replace(plan, connect_url=spawn_viewer(viewer_port))
        self.plan = plan
        self.recording_id, self.log_path, self.connect_url = plan.recording_id, plan.log_path, plan.connect_url
        self._decimator = Decimator(rate_hz)
        self.rec = open_stream(self.recording_id, plan.part("app"), self.connect_url, default_blueprint())
        log_desired_styles(self.rec)
        self.rec.log(ESTIMATE_AXES, rr.TransformAxes3D(0.25), static=True)
        log_series_names(self.rec, APP_CHANNELS)
        if desired_path_enu is not None:
            log_desired_path(self.rec, np.asarray(desired_path_enu, dtype=float))
        self._buf: RowBuffer | None = None
        self._last_t, self._last_p = 0.0, np.zeros(3)
        self._last_counts: dict[str, tuple[float, float]] = {}
        self._summary: RecordingSummary | None = None

    def plant_args(self) -> list[str]:
        """The `sitl-plant` arguments that make the plant write (or stream) its part of this recording."""
        return self.plan.plant_args()

    def _start(self, t: float, est: Estimate, controller: Controller,
               link_stats: Mapping[str, float] | None) -> Mapping[str, np.ndarray] | None:
        """Lay out the row at the first logged step; the signals() it called for that (None: the raw row)."""
        if est.n != 1:
            raise RecordingError(f"recording: a flight has one vehicle, got batch-first arrays of {est.n}")
        self._signal_row, width, cols, sig = _signal_source(controller)
        self._sig_slots = [(slice(_SIG + a, _SIG + b), key) for key, (a, b, _) in cols.items()]
        self._sig = signal_channels({key: b - a for key, (a, b, _) in cols.items()})
        self._sig_cols = {f"controller/{key}": slice(_SIG + a, _SIG + b) for key, (a, b, _) in cols.items()}
        self._sig_flags = [slice(_SIG + a, _SIG + b) for a, b, flag in cols.values() if flag]
        self._sig_end = _SIG + width
        self._link_keys = list(link_stats or {})
        self._link = link_channels(link_stats or {})
        rates = tuple(ch for ch, key in LINK_RATES if key in (link_stats or {}))
        log_series_names(self.rec, self._sig + self._link + rates)
        self._buf = RowBuffer(self._sig_end + len(self._link))
        log_marker(self.rec, TAKEOFF, t, est.p_enu[0], "take-off")
        return sig

    def on_tick(self, t: float, est: Estimate, ref: Reference, cmd: Command, controller: Controller,
                link_stats: LinkStats | None = None) -> None:
        """One control step of `controller`, whose signals are read only for the steps that are logged (its raw
        `signal_row` where it declares one, see `Controller`, else `signals()`). `link_stats` may be a
        zero-argument callable (the app's), called only for those steps too."""
        if not self._decimator.due(t):
            return
        link_stats = link_stats() if callable(link_stats) else link_stats
        sig = self._start(t, est, controller, link_stats) if self._buf is None else None
        r = self._buf.row(t)
        e, f, c = est, ref, cmd
        # The estimate, reference and command columns (APP_CHANNELS) in one call (23 slice assignments cost 50 %
        # more).
        np.concatenate((e.p_enu[0], e.v_enu[0], e.a_enu[0], e.q_enu_flu[0], e.omega_flu[0], e.omega_dot_flu[0],
                        f.p_enu, f.v_enu, f.a_enu, f.jerk_enu, f.snap_enu, (f.yaw, f.yaw_rate, f.yaw_acc),
                        c.thrust_n, c.torque_flu_nm[0], c.motor_speed_cmd_rad_s[0], c.saturated, c.q_sp_enu_flu[0],
                        c.rates_sp_flu[0]), out=r[0:_SIG])
        if self._signal_row is not None:
            self._signal_row(r[_SIG:self._sig_end])
        else:
            if sig is None:
                sig = controller.signals()
            for s, key in self._sig_slots:
                r[s] = sig[key]
        if link_stats is not None:
            r[self._sig_end:] = [link_stats.get(key, math.nan) for key in self._link_keys]
        self._last_t = t
        self._buf.step(self._sends)

    def on_event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """An app event (sequencer step, warning, shutdown reason) at the vehicle's time `t` [s] (its last
        telemetry sample: true before the first and after the last control step too), else the last tick's."""
        log_event(self.rec, APP_EVENTS, self._last_t if t is None else t, text, level)

    def on_statustext(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """A STATUSTEXT from the vehicle (level: rerun's TextLog level, e.g. from the MAV_SEVERITY), at `t` as
        `on_event`."""
        log_event(self.rec, STATUSTEXT, self._last_t if t is None else t, text, level)

    def _sends(self, sim_s: np.ndarray, wall_s: np.ndarray, v: np.ndarray) -> list[Send]:
        self._last_p = v[-1, 0:3].copy()   # the landing marker's position, once the last block is taken
        for s in self._sig_flags:          # 0/1 as signals() has them (bool there), whatever the raw row held
            v[:, s] = v[:, s] != 0.0
        index = time_columns(sim_s, wall_s)
        return (estimate_sends(self.rec, index, v[:, _EST]) + reference_sends(self.rec, index, v[:, _REF])
                + command_sends(self.rec, index, v[:, _CMD])
                + scalar_sends(self.rec, self._sig, self._sig_cols, index, v) + self._link_sends(index, sim_s, v))

    def _link_sends(self, index: list, sim_s: np.ndarray, v: np.ndarray) -> list[Send]:
        cols = {ch.path: slice(self._sig_end + i, self._sig_end + i + 1) for i, ch in enumerate(self._link)}
        sends = scalar_sends(self.rec, self._link, cols, index, v)
        for ch, key in LINK_RATES:
            if f"link/{key}" in cols:
                counts = v[:, cols[f"link/{key}"]]
                rates = _rates(sim_s, counts[:, 0], self._last_counts.get(key))
                self._last_counts[key] = (float(sim_s[-1]), float(counts[-1, 0]))
                sends += scalar_sends(self.rec, (ch,), {ch.path: slice(0, 1)}, index, rates[:, None])
        return sends

    def flush(self) -> None:
        """Send every buffered row now (the hook otherwise sends one entity per tick, FLUSH_ROWS at a time)."""
        if self._buf is not None:
            self._buf.drain(self._sends)

    def close(self) -> RecordingSummary:
        """Flush, close the app's part and merge it with the plant's part into the --log file (idempotent)."""
        if self._summary is not None:
            return self._summary
        self.flush()
        rows = 0 if self._buf is None else self._buf.taken
        if rows:   # the app logs its landing (HOLD) steps too: the last position is where the vehicle came down
            log_marker(self.rec, LANDING, self._last_t, self._last_p, "landing")
        try:
            self.rec.flush()
        except RuntimeError as exc:        # rerun's file writer has stopped: the disk filled up, or the file went
            self.rec.disconnect()
            raise RecordingError(f"--log {self.log_path}: the app's part could not be written: {exc} (disk full?); "
                                 f"the flight itself was not affected") from None
        self.rec.disconnect()
        plant = "not requested" if self.log_path is None else self._finish_file(rows)
        self._summary = RecordingSummary(self.log_path, self.recording_id, rows, plant)
        return self._summary

    def _finish_file(self, rows: int) -> str:
        """Merge the parts into --log; a failed merge keeps both parts and says so (the flight is over anyway)."""
        app, plant = self.plan.part("app"), self.plan.part("plant")
        if rows == 0 and self.log_path.exists():     # nothing flew: an earlier recording is worth more than none
            app.unlink(missing_ok=True)
            return f"nothing flew: {self.log_path} left as it was"
        state = part_state(plant, rows)
        if state == "missing":    # the app's part alone is the whole recording, footer included
            replace_checked(app, self.log_path, "--log")
            return state
        try:
            merge_parts([app, plant], self.log_path)
        except RecordingError as exc:
            return f"{state}; {exc}; the parts {app.name} and {plant.name} are kept"
        if state == "complete":
            app.unlink()
            plant.unlink()
            return "complete (merged)"
        # A plant still running (or killed): keep both parts, so that they can be merged again once it exits.
        return f"{state}; merge again when it has exited: rerun rrd merge {app} {plant} -o {self.log_path}"
