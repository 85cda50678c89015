"""Rerun recording of a flight, app side: the logging hook of the offboard app, part merging, SimResult logging.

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
import inspect
import math
import os
import subprocess
import uuid
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from offboard.controllers.base import Command, Estimate, Reference, Trajectory
from offboard.rerun_blueprint import default_blueprint
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording import (APP_CHANNELS, APP_EVENTS, COMMAND_CHANNELS, DESIRED, DESIRED_PATH,
                                          ESTIMATE_AXES, ESTIMATE_CHANNELS, ESTIMATE_EULER, ESTIMATE_POSE, LANDING,
                                          LINK_RATES, PATH_RATE_HZ, PLANT_CHANNELS, PLANT_WIDTH, REFERENCE_CHANNELS,
                                          SIM_TIMELINE, STATUSTEXT, TAKEOFF, Decimator, RecordingError, RowBuffer,
                                          Send, columns_send, controller_channels, euler_zyx, layout, link_channels,
                                          log_event, log_plant_statics, log_series_names, open_stream, plant_sends,
                                          pose_send, scalar_sends, send_scalar, signal_channels, signal_widths,
                                          time_columns)
from sitl_plant.vehicle.recording_plan import RecordingPlan

if TYPE_CHECKING:                    # an in-process run's types: a MAVLink flight never loads the plant's physics
    from offboard.simulate import SimResult
    from sitl_plant.disturbances import Disturbance


# --- sends per group (shared by the live hook and SimResult logging) --------------------------------------------
_EST_SLICES, _REF_SLICES, _CMD_SLICES = layout(ESTIMATE_CHANNELS), layout(REFERENCE_CHANNELS), layout(COMMAND_CHANNELS)
REF_WIDTH = 18
_SIG = 53   # the app's row: estimate 0:19, reference 19:37, command 37:53, controller signals, link statistics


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


def _run(sends: list[Send]) -> None:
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


# --- the rerun CLI (merge, verify) -----------------------------------------------------------------------------
def rerun_binary() -> Path:
    """The rerun CLI binary shipped in rerun-sdk (not the `rerun` wrapper script, whose PID is not the viewer's)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not os.access(path, os.X_OK):
        raise RecordingError(f"rerun CLI: {path} is missing or not executable (reinstall rerun-sdk)")
    return path


def _rerun(*args: str | os.PathLike) -> subprocess.CompletedProcess:
    env = dict(os.environ, RUST_LOG="warn")
    return subprocess.run([str(rerun_binary()), *map(str, args)], capture_output=True, text=True, env=env,
                          timeout=120)


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "no output"


def verify(path: str | os.PathLike, *, footers: bool = True) -> str | None:
    """None if `rerun rrd verify` accepts the file (with its footer, unless footers=False), else its complaint."""
    res = _rerun("rrd", "verify", f"--check-footers={'true' if footers else 'false'}", path)
    return None if res.returncode == 0 else _last_line(res.stdout + res.stderr)


def merge_parts(parts: list[Path], out: Path) -> None:
    """`rerun rrd merge` of the parts into `out` (complete, with footer); partial parts contribute what they hold.
    (`rerun rrd route`, which copies messages without decoding them at a fifth of the CPU, panics in rerun 0.41 on
    an app part of a MAVLink flight while building the footer: "assertion `left == right` failed", route.rs:257.)"""
    res = _rerun("rrd", "merge", "--continue-on-error", *parts, "-o", out)
    if res.returncode != 0:
        raise RecordingError(f"--log {out}: rerun rrd merge failed: {_last_line(res.stderr)}")


def has_footer(path: str | os.PathLike) -> bool:
    """Whether the .rrd ends with its footer, i.e. its writer closed it: one read of the manifest (10 ms for a
    30 s flight) where `verify` decodes every message (0.1-0.2 s)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RerunWarning)
            RrdReader(path).store()
    except (RuntimeError, OSError):   # rerun: "Legacy RRD without footer", or a frame cut short
        return False
    return True


def timed_rows(path: str | os.PathLike) -> dict[str, int]:
    """Non-static rows per entity path ("/plant/position": 7500, ...) of an .rrd, from its chunk headers."""
    rows: dict[str, int] = {}
    with warnings.catch_warnings():   # a part without footer (killed writer) is read by a full scan, as intended
        warnings.simplefilter("ignore", RerunWarning)
        chunks = RrdReader(path).stream().to_chunks()
    for chunk in chunks:
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def part_state(path: Path, expected_rows: int) -> str:
    """'complete', 'missing' or 'partial (<why>): n of m rows' for the plant's part of a flight of m steps."""
    if not path.exists():
        return "missing"
    if has_footer(path):
        return "complete"
    problem = verify(path) or "no footer"
    rows = timed_rows(path).get("/" + PLANT_CHANNELS[0].path, 0)
    return f"partial ({problem}): {rows} plant rows for {expected_rows} control steps"


# --- the logging hook of a MAVLink flight ----------------------------------------------------------------------
Signals = Mapping[str, np.ndarray] | Callable[[], Mapping[str, np.ndarray]]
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


def _spawn_viewer(port: int) -> str:
    """Start a native viewer listening on `port`; its gRPC URL, for this process and the plant's `--connect`."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RecordingError("--spawn: no display (DISPLAY / WAYLAND_DISPLAY unset); use --log FILE.rrd")
    rr.spawn(port=port, connect=False, hide_welcome_screen=True, executable_path=str(rerun_binary()))
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _signal_source(signals: Signals) -> tuple[Callable[[np.ndarray], None] | None, int,
                                             dict[str, tuple[int, int, bool]], Mapping[str, np.ndarray] | None]:
    """Where the hook's controller signals come from: (the controller's `signal_row` or None, the row width, key
    -> (start, stop, 0/1 flag) in that row, the signals() called to find out or None). The raw row (see
    `Controller`) when `signals` is a controller's own method and the controller has one: one copy per step
    instead of signals()'s 20 arrays and their 20 copies (15-25 us per step); else signals()'s arrays one after
    the other."""
    controller = signals.__self__ if inspect.ismethod(signals) else None    # the Controller of `ctl.signals`
    layout = controller.signal_layout() if controller is not None else None
    if layout is not None:
        width, cols = layout
        return controller.signal_row, width, cols, None
    sig = signals() if callable(signals) else signals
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
            plan = dataclasses.replace(plan, connect_url=_spawn_viewer(viewer_port))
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

    def _start(self, t: float, est: Estimate, signals: Signals,
               link_stats: Mapping[str, float] | None) -> Mapping[str, np.ndarray] | None:
        """Lay out the row at the first logged step; the signals() it called for that (None: the raw row)."""
        if est.n != 1:
            raise RecordingError(f"recording: a flight has one vehicle, got batch-first arrays of {est.n}")
        self._signal_row, width, cols, sig = _signal_source(signals)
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

    def on_tick(self, t: float, est: Estimate, ref: Reference, cmd: Command, signals: Signals,
                link_stats: LinkStats | None = None) -> None:
        """One control step. `signals` and `link_stats` may be zero-argument callables (the controller's
        `signals` method, the app's `link_stats`): they are called only for the steps that are logged, and a
        controller with `signal_row` (see `Controller`) gets that called instead of `signals`."""
        if not self._decimator.due(t):
            return
        link_stats = link_stats() if callable(link_stats) else link_stats
        sig = self._start(t, est, signals, link_stats) if self._buf is None else None
        r = self._buf.row(t)
        e, f, c = est, ref, cmd
        # Columns 0:53: ESTIMATE_CHANNELS 0:19, REFERENCE_CHANNELS 19:37, COMMAND_CHANNELS 37:53, in one call
        # (23 slice assignments cost 50 % more).
        np.concatenate((e.p_enu[0], e.v_enu[0], e.a_enu[0], e.q_enu_flu[0], e.omega_flu[0], e.omega_dot_flu[0],
                        f.p_enu, f.v_enu, f.a_enu, f.jerk_enu, f.snap_enu, (f.yaw, f.yaw_rate, f.yaw_acc),
                        c.thrust_n, c.torque_flu_nm[0], c.motor_speed_cmd_rad_s[0], c.saturated, c.q_sp_enu_flu[0],
                        c.rates_sp_flu[0]), out=r[0:_SIG])
        if self._signal_row is not None:
            self._signal_row(r[_SIG:self._sig_end])
        else:
            if sig is None:
                sig = signals() if callable(signals) else signals
            for s, key in self._sig_slots:
                r[s] = sig[key]
        if link_stats is not None:
            r[self._sig_end:] = [link_stats.get(key, math.nan) for key in self._link_keys]
        self._last_t = t
        self._buf.step(self._sends)

    def on_event(self, text: str, level: str = "INFO") -> None:
        """An app event (sequencer step, warning, shutdown reason) at the last tick's time."""
        log_event(self.rec, APP_EVENTS, self._last_t, text, level)

    def on_statustext(self, text: str, level: str = "INFO") -> None:
        """A STATUSTEXT from the vehicle (level: rerun's TextLog level, e.g. from the MAV_SEVERITY)."""
        log_event(self.rec, STATUSTEXT, self._last_t, text, level)

    def _sends(self, sim_s: np.ndarray, wall_s: np.ndarray, v: np.ndarray) -> list[Send]:
        self._last_p = v[-1, 0:3].copy()   # the landing marker's position, once the last block is taken
        for s in self._sig_flags:          # 0/1 as signals() has them (bool there), whatever the raw row held
            v[:, s] = v[:, s] != 0.0
        index = time_columns(sim_s, wall_s)
        return (estimate_sends(self.rec, index, v[:, 0:19]) + reference_sends(self.rec, index, v[:, 19:37])
                + command_sends(self.rec, index, v[:, 37:53])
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
            app.replace(self.log_path)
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


# --- an in-process flight (offboard simulate --log) ------------------------------------------------------------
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
    url = _spawn_viewer(viewer_port) if spawn else None
    rec = open_stream(recording_id, log_path, url, default_blueprint())
    log_plant_statics(rec, true_params, nominal)
    log_desired_styles(rec)
    log_series_names(rec, REFERENCE_CHANNELS + COMMAND_CHANNELS)
    log_desired_path(rec, sample_path(trajectory, float(result.t[-1])))
    index = time_columns(result.t)
    plant = _plant_block(result, vehicle, true_params, disturbance)
    _run(plant_sends(rec, index, plant) + reference_sends(rec, index, _reference_block(trajectory, result.t))
         + command_sends(rec, index, _command_block(result, vehicle)))
    if result.signals:
        channels = controller_channels({key: value[0] for key, value in result.signals.items()})
        log_series_names(rec, channels)
        block = np.column_stack([np.reshape(a[:, vehicle], (len(result.signals_t), -1))
                                 for a in result.signals.values()]).astype(float)
        _run(scalar_sends(rec, channels, layout(channels), time_columns(result.signals_t), block))
    log_marker(rec, TAKEOFF, float(result.t[0]), plant[0, 0:3], "take-off")
    log_marker(rec, LANDING, float(result.t[-1]), plant[-1, 0:3], "landing")
    rec.flush()
    rec.disconnect()
    return recording_id
