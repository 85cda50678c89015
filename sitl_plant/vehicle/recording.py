"""Rerun recording of a flight: what both processes share (the plant's logger is `sitl_plant.recording`).

One flight is one recording: application id `APPLICATION_ID`, one recording id, every row on the `sim_time`
timeline (duration, simulated seconds) plus `wall_time` (timestamp). The plant process and the offboard app each
write their own part (.rrd) with the same recording id and the app merges the parts when the flight ends
(`offboard.logs.recorder`), or both stream to one viewer. The plant never imports `offboard`, so everything both
sides use lives here: names, the `Channel` table type, the row buffer that batches rows into one `send_columns`
per entity, and the vehicle's 3D body. docs/recording.md has the one table of every entity path (unit, frame,
rate, source); `entity_table()` is that table in code (tests/test_recording_docs.py keeps the two equal).

Rows are buffered in numpy and sent with one `send_columns` call per entity per block, because a call costs
0.1-0.3 ms whatever its length (bench/bench_logging.py): one `log` call per entity and tick would cost more than
the control step itself.
"""
from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import pyarrow as pa
import rerun as rr

from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.recording_plan import RecordingError, check_log_path, check_rate, check_recording_id
from sitl_plant.vehicle.rotations import euler_zyx

APPLICATION_ID = "mrise-offboard"
SIM_TIMELINE = "sim_time"      # duration [s] of simulated time, the same clock on both sides
WALL_TIMELINE = "wall_time"    # timestamp of the host clock when the row was taken
DEFAULT_PLANT_RATE_HZ = 250.0  # ground truth at the default control rate, so truth and estimate rows pair up
FLUSH_ROWS = 1250              # rows per block: 5 s at 250 Hz (live viewers see a block per wall second or so)
FLUSH_WALL_S = 1.0             # ... or at least once per wall second, for live viewers and killed writers
LOCKSTEP_SPEEDUP = 2.0         # a block whose sim time ran this much faster than wall time is sent at once

# World entities (3D view, ENU, z up, metres).
WORLD = "world"
VEHICLE = "world/vehicle"                  # Transform3D: true pose (plant)
VEHICLE_ARMS = "world/vehicle/arms"        # static body geometry in body FLU
VEHICLE_ROTORS = "world/vehicle/rotors"
VEHICLE_HEADING = "world/vehicle/heading"
DISTURBANCE = "world/disturbance"          # Arrows3D: d_1 at the vehicle, DISTURBANCE_M_PER_N long
DISTURBANCE_M_PER_N = 1.0
FLOWN_PATH = "world/flown_path"            # Points3D: true positions (the blueprint shows t = 0 .. cursor)
PLANT_EVENTS = "plant/events"              # TextLog: mode, arming, failsafe, lockstep
PLANT_PARAMETERS = "plant/parameters"      # TextDocument (static): true and nominal parameters
PLANT_PX4_PARAMETERS = "plant/px4_parameters"   # TextDocument at each arming: the PX4 parameters then in force


@dataclass(frozen=True)
class Channel:
    """One scalar entity: `len(series)` consecutive columns of a row buffer, plotted as named series."""

    path: str
    series: tuple[str, ...]
    unit: str
    frame: str
    source: str

    @property
    def width(self) -> int:
        return len(self.series)


XYZ, RPY, WXYZ, ROTORS = ("x", "y", "z"), ("roll", "pitch", "yaw"), ("w", "x", "y", "z"), ("u1", "u2", "u3", "u4")
_PLANT = "plant (truth)"

# Plant rows: the order is the row layout `PlantRecorder.on_step` fills (plant/euler is derived at flush).
PLANT_CHANNELS: tuple[Channel, ...] = (
    Channel("plant/position", XYZ, "m", "world ENU", _PLANT),
    Channel("plant/velocity", XYZ, "m/s", "world ENU", _PLANT),
    Channel("plant/quaternion", WXYZ, "1", "body FLU -> world ENU", _PLANT),
    Channel("plant/body_rates", ("p", "q", "r"), "rad/s", "body FLU", _PLANT),
    Channel("plant/motor_speed", ROTORS, "rad/s", "rotor i (+ layout)", _PLANT),
    Channel("plant/motor_command", ("u_c1", "u_c2", "u_c3", "u_c4"), "rad/s", "rotor i, clipped as applied", _PLANT),
    Channel("plant/thrust", ("T",), "N", "body +z", _PLANT),
    Channel("plant/torque", ("tau_phi", "tau_theta", "tau_psi"), "N m", "body FLU", _PLANT),
    Channel("plant/d1", XYZ, "N", "world ENU", _PLANT),
    Channel("plant/d2", XYZ, "N m", "body FLU", _PLANT),
)
PLANT_EULER = Channel("plant/euler", RPY, "rad", "ZYX of plant/quaternion", _PLANT)
# The simulated battery (sitl_plant.battery), only in the plant process's part: simulate mode has no battery.
PLANT_BATTERY = Channel("plant/battery", ("voltage", "current", "used", "remaining"), "V, A, mAh, 1",
                        "pack terminals; current > 0 discharging", _PLANT)

# --- the app's entities (offboard.logs.recorder logs them; here so that the blueprint and docs have one source)
ESTIMATE_POSE = "world/estimate"            # Transform3D: the estimate the controller used
ESTIMATE_AXES = "world/estimate/axes"       # static TransformAxes3D
DESIRED = "world/desired"                   # Points3D: P_d (the blueprint shows t = 0 .. cursor)
DESIRED_PATH = "world/desired_path"         # LineStrips3D (static): the whole desired path
TAKEOFF = "world/takeoff"                   # Points3D: first position
LANDING = "world/landing"                   # Points3D: the last position logged (after the landing)
APP_EVENTS = "app/events"                   # TextLog: sequencer steps, warnings, shutdown
STATUSTEXT = "link/statustext"              # TextLog: STATUSTEXT from the vehicle
PATH_RATE_HZ = 50.0                         # desired path sampling of a known trajectory

_EST, _REF, _CMD, _CTL = "estimate (app)", "reference (app)", "command (app)", "controller (app)"
ESTIMATE_CHANNELS: tuple[Channel, ...] = (
    Channel("estimate/position", XYZ, "m", "world ENU", _EST),
    Channel("estimate/velocity", XYZ, "m/s", "world ENU", _EST),
    Channel("estimate/acceleration", XYZ, "m/s^2", "world ENU", _EST),
    Channel("estimate/quaternion", WXYZ, "1", "body FLU -> world ENU", _EST),
    Channel("estimate/body_rates", ("p", "q", "r"), "rad/s", "body FLU", _EST),
    Channel("estimate/body_acceleration", ("p_dot", "q_dot", "r_dot"), "rad/s^2", "body FLU", _EST),
)
ESTIMATE_EULER = Channel("estimate/euler", RPY, "rad", "ZYX of estimate/quaternion", _EST)
REFERENCE_CHANNELS: tuple[Channel, ...] = (
    Channel("reference/position", XYZ, "m", "world ENU", _REF),
    Channel("reference/velocity", XYZ, "m/s", "world ENU", _REF),
    Channel("reference/acceleration", XYZ, "m/s^2", "world ENU", _REF),
    Channel("reference/jerk", XYZ, "m/s^3", "world ENU", _REF),
    Channel("reference/snap", XYZ, "m/s^4", "world ENU", _REF),
    Channel("reference/yaw", ("psi_d", "psi_d_dot", "psi_d_ddot"), "rad, rad/s, rad/s^2", "ENU yaw", _REF),
)
COMMAND_CHANNELS: tuple[Channel, ...] = (
    Channel("command/thrust", ("T",), "N", "body +z", _CMD),
    Channel("command/torque", ("tau_phi", "tau_theta", "tau_psi"), "N m", "body FLU", _CMD),
    Channel("command/motor_speed", ROTORS, "rad/s", "rotor i", _CMD),
    Channel("command/saturated", ("saturated",), "0/1", "-", _CMD),
    Channel("command/attitude_sp", WXYZ, "1", "body FLU -> world ENU", _CMD),
    Channel("command/rates_sp", ("p", "q", "r"), "rad/s", "body FLU", _CMD),
)

# Controller.signals() keys with their documented series, unit and frame (the adaptive MRISE's; control-law.md
# section 3). Other keys are logged as controller/<key> with numbered series.
CONTROLLER_SIGNALS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "xi1": (XYZ, "m", "world ENU, P - P_d"),
    "xi2": (XYZ, "m/s", "world ENU"),
    "eta1": (XYZ, "m/s^2", "world ENU"),
    "xi3": (("phi", "theta", "psi"), "rad", "Euler ZYX, omega - omega_d"),
    "xi4": (("phi", "theta", "psi"), "rad/s", "Euler ZYX"),
    "eta2": (("phi", "theta", "psi"), "rad/s^2", "Euler ZYX"),
    "omega_d": (("phi_d", "theta_d", "psi_d"), "rad", "Euler ZYX, command-filtered"),
    "omega_d_dot": (("phi_d", "theta_d", "psi_d"), "rad/s", "Euler ZYX"),
    "omega_d_ddot": (("phi_d", "theta_d", "psi_d"), "rad/s^2", "Euler ZYX"),
    "F_V": (XYZ, "m/s^2", "world ENU, thrust acceleration"),
    "tau_Omega": (("phi", "theta", "psi"), "rad/s^2", "angular acceleration"),
    "lambda_hat_1": (XYZ, "m/s^3", "per axis of eta1"),
    "lambda_hat_2": (("phi", "theta", "psi"), "rad/s^3", "per axis of eta2"),
    "thrust": (("T",), "N", "body +z, m_nom ||F_V||"),
    "phi_d_raw": (("phi_d",), "rad", "before the command filter"),
    "theta_d_raw": (("theta_d",), "rad", "before the command filter"),
    "phi_d": (("phi_d",), "rad", "command-filtered"),
    "theta_d": (("theta_d",), "rad", "command-filtered"),
    "tilt_limited": (("tilt_limited",), "0/1", "-"),
    "saturated": (("saturated",), "0/1", "nominal mixer"),
    "torque_scale": (("rho",), "-", "body-torque scale, 1 when off"),
}

APP_CHANNELS = ESTIMATE_CHANNELS + (ESTIMATE_EULER,) + REFERENCE_CHANNELS + COMMAND_CHANNELS


# link_stats keys the app passes on each tick, with their unit; other keys are logged as link/<key> too.
LINK_KEYS: dict[str, tuple[str, str]] = {
    "messages_received": ("count", "cumulative, plant -> app"),
    "messages_sent": ("count", "cumulative, app -> plant"),
    "lost": ("count", "cumulative sequence gaps"),
    "signature_failures": ("count", "cumulative bad, replayed or refused unsigned frames"),
    "latency_s": ("s", "setpoint sent -> next telemetry received (wall)"),
    "loop_compute_s": ("s", "wall time of one control step"),
    "deadline_misses": ("count", "cumulative control steps later than their period"),
}
_LINK = "link (app)"
# Derived at flush from the cumulative counters, when the app passes them: messages per simulated second.
LINK_RATES: tuple[tuple[Channel, str], ...] = (
    (Channel("link/rx_per_s", ("rx",), "1/s", "plant -> app, per simulated second", _LINK), "messages_received"),
    (Channel("link/tx_per_s", ("tx",), "1/s", "app -> plant, per simulated second", _LINK), "messages_sent"),
)


def signal_widths(signals: Mapping[str, np.ndarray]) -> dict[str, int]:
    """Values per vehicle of each of a controller's signals() (batch-first arrays), in its key order."""
    return {key: int(np.prod(np.shape(value)[1:], dtype=int)) for key, value in signals.items()}


def controller_channels(signals: Mapping[str, np.ndarray]) -> tuple[Channel, ...]:
    """The channels of one controller's signals() (vehicle 0), in its key order."""
    return signal_channels(signal_widths(signals))


def signal_channels(widths: Mapping[str, int]) -> tuple[Channel, ...]:
    """The channels of controller signals given as key -> values per vehicle, in key order."""
    out = []
    for key, width in widths.items():
        series, unit, frame = CONTROLLER_SIGNALS.get(key, (tuple(str(i) for i in range(width)), "", ""))
        if len(series) != width:
            raise RecordingError(f"controller signal {key}: expected {len(series)} values per vehicle, got {width}")
        out.append(Channel(f"controller/{key}", series, unit, frame, _CTL))
    return tuple(out)


def link_channels(stats: Mapping[str, float]) -> tuple[Channel, ...]:
    return tuple(Channel(f"link/{key}", (key,), LINK_KEYS.get(key, ("", ""))[0], LINK_KEYS.get(key, ("", ""))[1],
                         _LINK) for key in stats)


# Rates of the docs table (docs/recording.md), by where a row comes from.
PLANT_RATE = "plant log rate (250 Hz); simulate: control rate"
TICK_RATE = "every control step (250 Hz); simulate: control rate"
NOT_IN_SIMULATE = "not in simulate"
APP_ONLY_RATE = f"every control step (250 Hz); {NOT_IN_SIMULATE}"
SIGNAL_RATE = "every control step; simulate: every signals_every-th step"
ONCE = "static"

# The entities that are not scalar channels: (path, archetype, unit, frame, rate, source).
OTHER_ENTITIES: tuple[tuple[str, str, str, str, str, str], ...] = (
    (WORLD, "ViewCoordinates", "m", "world ENU, z up", ONCE, "both"),
    (VEHICLE, "Transform3D", "m", "body FLU -> world ENU", PLANT_RATE, _PLANT),
    (VEHICLE_ARMS, "LineStrips3D", "m", "body FLU", ONCE, _PLANT),
    (VEHICLE_ROTORS, "Ellipsoids3D", "m", "body FLU; red CW (1, 3), blue CCW (2, 4)", ONCE, _PLANT),
    (VEHICLE_HEADING, "Arrows3D", "m", "body FLU +x", ONCE, _PLANT),
    (DISTURBANCE, "Arrows3D", f"{DISTURBANCE_M_PER_N} m per N", "world ENU, at the vehicle", PLANT_RATE, _PLANT),
    (FLOWN_PATH, "Points3D", "m", "world ENU", PLANT_RATE, _PLANT),
    (PLANT_EVENTS, "TextLog", "-", "-", "on change", _PLANT),
    (PLANT_PARAMETERS, "TextDocument", "field names", "-", ONCE, _PLANT),
    (PLANT_PX4_PARAMETERS, "TextDocument", "PX4's units", "-", "at each arming", _PLANT),
    (ESTIMATE_POSE, "Transform3D", "m", "body FLU -> world ENU", APP_ONLY_RATE, _EST),
    (ESTIMATE_AXES, "TransformAxes3D", "m", "body FLU", f"{ONCE}; {NOT_IN_SIMULATE}", _EST),
    (DESIRED, "Points3D", "m", "world ENU", TICK_RATE, _REF),
    (DESIRED_PATH, "LineStrips3D", "m", "world ENU", f"{ONCE} ({PATH_RATE_HZ:g} Hz samples)", _REF),
    (TAKEOFF, "Points3D", "m", "world ENU", "once, first step", _EST),
    (LANDING, "Points3D", "m", "world ENU", "once, last step", _EST),
    (APP_EVENTS, "TextLog", "-", "-", "on event", "app"),
    (STATUSTEXT, "TextLog", "-", "-", "on message", _LINK),
    ("controller/<key>", "Scalars", "-", "-", "as the documented signals", _CTL + ": any other signals() key"),
)


def entity_table() -> list[tuple[str, str, str, str, str, str, str]]:
    """Every documented entity: (path, archetype, series, unit, frame, rate, source), the docs/recording.md table."""
    def scalar(ch: Channel, rate: str) -> tuple[str, str, str, str, str, str, str]:
        return (ch.path, "Scalars", ", ".join(ch.series), ch.unit, ch.frame, rate, ch.source)

    rows = [scalar(ch, PLANT_RATE) for ch in PLANT_CHANNELS + (PLANT_EULER,)]
    rows.append(scalar(PLANT_BATTERY, f"plant log rate (250 Hz); {NOT_IN_SIMULATE}"))
    rows += [scalar(ch, APP_ONLY_RATE) for ch in ESTIMATE_CHANNELS + (ESTIMATE_EULER,)]
    rows += [scalar(ch, TICK_RATE) for ch in REFERENCE_CHANNELS + COMMAND_CHANNELS]
    rows += [scalar(ch, SIGNAL_RATE) for ch in controller_channels(
        {key: np.zeros((1, len(series))) for key, (series, _, _) in CONTROLLER_SIGNALS.items()})]
    rows += [scalar(ch, APP_ONLY_RATE) for ch in link_channels(LINK_KEYS) + tuple(ch for ch, _ in LINK_RATES)]
    rows += [(path, kind, "", unit, frame, rate, source) for path, kind, unit, frame, rate, source in OTHER_ENTITIES]
    return rows


def layout(channels: Sequence[Channel]) -> dict[str, slice]:
    """Column slice of every channel path in a row made of `channels` in order."""
    out, start = {}, 0
    for ch in channels:
        out[ch.path] = slice(start, start + ch.width)
        start += ch.width
    return out


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """(n, 4) (w, x, y, z) -> rerun's (x, y, z, w)."""
    return q[:, [1, 2, 3, 0]]


# --- streams ---------------------------------------------------------------------------------------------------
def open_stream(recording_id: str, path: str | os.PathLike | None = None, connect_url: str | None = None,
                blueprint=None) -> rr.RecordingStream:
    """A recording stream of this flight writing to `path` (.rrd) and/or streaming to a viewer at `connect_url`."""
    check_recording_id(recording_id)
    sinks = []
    if path is not None:
        sinks.append(rr.FileSink(str(check_log_path(path))))
    if connect_url is not None:
        if not connect_url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise RecordingError(f"--connect {connect_url}: expected rerun+http://HOST:PORT/proxy")
        sinks.append(rr.GrpcSink(connect_url))
    if not sinks:
        raise RecordingError("recording: give a file (--log) or a viewer (--connect / --spawn)")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def log_series_names(rec: rr.RecordingStream, channels: Sequence[Channel]) -> None:
    """Static series names (the plot legends) of every channel."""
    for ch in channels:
        rec.log(ch.path, rr.SeriesLines(names=list(ch.series)), static=True)


def time_columns(sim_s: np.ndarray, wall_s: np.ndarray | None = None) -> list[rr.TimeColumn]:
    index = [rr.TimeColumn(SIM_TIMELINE, duration=sim_s)]
    return index if wall_s is None else index + [rr.TimeColumn(WALL_TIMELINE, timestamp=wall_s)]


Send = Callable[[], None]   # one deferred `send_columns` call


class _Arrow:
    """A ready pyarrow array as a `rerun.ComponentBatchLike`."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


_SCALARS = rr.Scalars.descriptor_scalars()


def send_scalar(rec: rr.RecordingStream, path: str, index: list[rr.TimeColumn], block: np.ndarray) -> None:
    """`rr.Scalars.columns(scalars=block)` built straight from the float64 block: about half its cost."""
    n, k = block.shape
    column = rr.ComponentColumn(_SCALARS, _Arrow(pa.array(np.ascontiguousarray(block).reshape(-1))),
                                offsets=np.arange(0, n * k + 1, k, dtype=np.int32))
    rec.send_columns(path, indexes=index, columns=[column])


def scalar_sends(rec: rr.RecordingStream, channels: Sequence[Channel], slices: dict[str, slice],
                 index: list[rr.TimeColumn], values: np.ndarray) -> list[Send]:
    """One send per channel of the (n, width) block `values`."""
    return [partial(send_scalar, rec, ch.path, index, values[:, slices[ch.path]]) for ch in channels]


def px4_parameters_markdown(values: dict[str, float], int_names: frozenset[str] = frozenset()) -> str:
    """The PX4 parameters as a Markdown table (| name | value | type |), the form PLANT_PX4_PARAMETERS holds and
    the ULog export reads back (INT32 parameters as integers)."""
    lines = ["| name | value | type |", "|---|---|---|"]
    for name in sorted(values):
        kind = "INT32" if name in int_names else "FLOAT"
        value = int(values[name]) if kind == "INT32" else repr(float(values[name]))
        lines.append(f"| {name} | {value} | {kind} |")
    return "\n".join(lines)


def parse_px4_parameters(markdown: str) -> dict[str, int | float]:
    """The inverse of `px4_parameters_markdown` (ints stay ints)."""
    out: dict[str, int | float] = {}
    for line in markdown.splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3:
            out[cells[0]] = int(cells[1]) if cells[2] == "INT32" else float(cells[1])
    return out


def log_event(rec: rr.RecordingStream, path: str, t: float, text: str, level: str = "INFO") -> None:
    rec.set_time(SIM_TIMELINE, duration=t)
    rec.set_time(WALL_TIMELINE, timestamp=time.time())
    rec.log(path, rr.TextLog(text, level=level))


class Decimator:
    """`due(t)`: the first call in each period 1 / rate_hz of simulated time (every call with rate_hz None)."""

    def __init__(self, rate_hz: float | None) -> None:
        self._period = None if check_rate(rate_hz) is None else 1.0 / rate_hz
        self._last = -1

    def due(self, t: float) -> bool:
        if self._period is None:
            return True
        k = math.floor(t / self._period + 1e-6)   # the period t falls in (t on the grid counts as its start)
        if k <= self._last:
            return False
        self._last = k
        return True


class RowBuffer:
    """Rows of float64 columns with their sim and wall times, and the sends of the rows already taken.

    `row(t)` hands out the next row to fill (a view). `step(make_sends)` is called once per row: when the buffer
    is full or older than FLUSH_WALL_S of wall time it takes the rows and gets their sends (one `send_columns`
    per entity) from `make_sends(sim_s, wall_s, values)`. A block that ran in real time is sent one entity per
    tick, so that no tick of a real-time loop stalls for the whole block (5-15 ms); a block that ran faster than
    real time (lockstep) is sent at once: no deadline waits there, and one send per tick would wake rerun's writer
    threads at every tick on the CPU the two lockstep processes share. `drain(make_sends)` sends everything now.
    """

    def __init__(self, width: int, capacity: int = FLUSH_ROWS, max_age_s: float = FLUSH_WALL_S) -> None:
        self.values = np.zeros((capacity, width))
        self.sim_s = np.empty(capacity)
        self.wall_s = np.empty(capacity)
        self.n = 0
        self.taken = 0                  # rows taken so far
        self._max_age_s = max_age_s
        self._since = time.monotonic()
        self._sends: deque[Send] = deque()

    def row(self, t: float) -> np.ndarray:
        i = self.n
        self.sim_s[i] = t
        self.wall_s[i] = time.time()
        self.n = i + 1
        return self.values[i]

    def step(self, make_sends: Callable[[np.ndarray, np.ndarray, np.ndarray], list[Send]]) -> None:
        if self.n == len(self.sim_s) or (self.n and time.monotonic() - self._since > self._max_age_s):
            sim_s, wall_s, values = self._take()
            self._sends.extend(make_sends(sim_s, wall_s, values))
            if sim_s[-1] - sim_s[0] > LOCKSTEP_SPEEDUP * (wall_s[-1] - wall_s[0]):
                self._run_all()
        if self._sends:
            self._sends.popleft()()

    def drain(self, make_sends: Callable[[np.ndarray, np.ndarray, np.ndarray], list[Send]]) -> None:
        if self.n:
            self._sends.extend(make_sends(*self._take()))
        self._run_all()

    def _run_all(self) -> None:
        while self._sends:
            self._sends.popleft()()

    def _take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, self.n = self.n, 0
        self.taken += n
        self._since = time.monotonic()
        return self.sim_s[:n].copy(), self.wall_s[:n].copy(), self.values[:n].copy()


# --- the vehicle in 3D -----------------------------------------------------------------------------------------
def log_vehicle_body(rec: rr.RecordingStream, arm_length_m: float) -> None:
    """Static "+" body under world/vehicle (body FLU): arms, rotors (1, 3 clockwise: red; 2, 4: blue), heading."""
    arm = arm_length_m
    rotors = np.array([[-arm, 0, 0], [0, -arm, 0], [arm, 0, 0], [0, arm, 0]])   # rotor i at -x, -y, +x, +y
    radius = 0.45 * arm
    rec.log(VEHICLE_ARMS, rr.LineStrips3D([rotors[[0, 2]], rotors[[1, 3]]], radii=0.012,
                                          colors=[(60, 60, 60)]), static=True)
    rec.log(VEHICLE_ROTORS, rr.Ellipsoids3D(centers=rotors, half_sizes=[(radius, radius, 0.006)] * 4,
                                            colors=[(220, 60, 60), (60, 110, 220)] * 2, fill_mode="Solid"),
            static=True)
    rec.log(VEHICLE_HEADING, rr.Arrows3D(vectors=[(1.6 * arm, 0, 0)], radii=0.012, colors=[(250, 170, 0)]),
            static=True)


def columns_send(rec: rr.RecordingStream, path: str, index: list[rr.TimeColumn], make_columns: Callable) -> Send:
    """A deferred `send_columns` of an archetype's columns, built when sent."""
    return lambda: rec.send_columns(path, indexes=index, columns=make_columns())


def pose_send(rec: rr.RecordingStream, path: str, index: list[rr.TimeColumn], p_enu: np.ndarray,
              q_wxyz: np.ndarray) -> Send:
    return columns_send(rec, path, index, lambda: rr.Transform3D.columns(translation=p_enu,
                                                                         quaternion=quat_wxyz_to_xyzw(q_wxyz)))


def parameters_markdown(true: VehicleParams, nominal: VehicleParams | None = None) -> str:
    """The true parameter set as a markdown table, with the nominal one the controller gets and the relative
    uncertainty true / nominal - 1 when `nominal` is known."""
    lines = [f"# Plant parameters: {true.name}", ""]
    lines += ["| field | true | nominal | true / nominal - 1 |", "|---|---|---|---|"] if nominal else \
        ["| field | true |", "|---|---|"]
    for name in true.__dataclass_fields__:
        if name == "name":
            continue
        value = getattr(true, name)
        if nominal is None:
            lines.append(f"| {name} | {value} |")
            continue
        ref = getattr(nominal, name)
        rel = [a / b - 1.0 if b else 0.0 for a, b in zip(np.atleast_1d(value), np.atleast_1d(ref))]
        lines.append(f"| {name} | {value} | {ref} | {', '.join(f'{r:+.1%}' for r in rel)} |")
    return "\n".join(lines)


PLANT_WIDTH = 31
_PLANT_SLICES = layout(PLANT_CHANNELS)


def log_plant_statics(rec: rr.RecordingStream, params: VehicleParams, nominal: VehicleParams | None = None) -> None:
    log_series_names(rec, PLANT_CHANNELS + (PLANT_EULER,))
    log_vehicle_body(rec, params.arm_length_m)
    rec.log(DISTURBANCE, rr.Arrows3D.from_fields(radii=0.02, colors=[(230, 40, 40)]), static=True)
    rec.log(FLOWN_PATH, rr.Points3D.from_fields(radii=0.015, colors=[(60, 140, 255)]), static=True)
    rec.log(PLANT_PARAMETERS, rr.TextDocument(parameters_markdown(params, nominal),
                                              media_type="text/markdown"), static=True)


def plant_sends(rec: rr.RecordingStream, index: list[rr.TimeColumn], v: np.ndarray) -> list[Send]:
    """Every plant entity of the (n, PLANT_WIDTH) block `v`: the scalars, Euler angles, pose, d_1 arrow, path."""
    p, q = v[:, 0:3], v[:, 6:10]
    return scalar_sends(rec, PLANT_CHANNELS, _PLANT_SLICES, index, v) + [
        lambda: send_scalar(rec, PLANT_EULER.path, index, euler_zyx(q)),
        pose_send(rec, VEHICLE, index, p, q),
        columns_send(rec, DISTURBANCE, index, lambda: rr.Arrows3D.columns(
            origins=p, vectors=DISTURBANCE_M_PER_N * v[:, 25:28])),
        columns_send(rec, FLOWN_PATH, index, lambda: rr.Points3D.columns(positions=p)),
    ]
