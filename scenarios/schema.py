"""Scenario files: one TOML file per flight (or per comparison sweep), validated on load into a frozen `Scenario`.

docs/scenarios.md describes every key; in short:

    name = "hover_gust"            # default: the file name; letters, digits, '_' and '-'
    description = "one line"
    kind = "flight"                # "flight" (one MAVLink run, `scenarios run`) or "sweep" (`scenarios sweep`)
    seed = 1                       # master seed: uncertainty sample, sensor noise, link impairments
    vehicle = "os4"                # nominal parameter set (the controller's), shipped name or .toml
    trajectory = "helix:z=2"       # offboard.trajectories.from_spec; minsnap:FILE relative to this file
    duration_s = 30.0              # trajectory phase after the take-off [s]
    clock = "lockstep"             # or "realtime"
    [uncertainty]  level (fraction or {param = fraction}), distribution, deltas {param = fraction}, seed
    [controller]   name, gains (shipped name or file), set {gain = value}
    [setpoints]    mode ("actuator" | "rates"), rate_hz
    [disturbance]  d1 = [...], d2 = [...]  (sitl_plant.disturbances.disturbance_from_dict)
    [sensors]      IMU noise (sitl_plant.sensors.ImuNoise fields)
    [link]         impairments (sitl_plant.impairments.LinkImpairments fields)
    [failsafe]     action, hold_delay_s, offboard_loss_timeout_s
    [px4_params]   PX4 parameters of the plant by name
    [faults]       stop_setpoints_at_s (the app goes silent at that trajectory time)
    [criteria]     max_saturation_s, land_and_disarm, failsafe, diverged, app_exit, [[criteria.error]]
                   (a sweep: only diverged = false, "no vehicle of the grid may diverge")
    [sweep]        controllers, levels, disturbance, seeds, start, windows_s, gains (kind = "sweep" only)

Every problem raises `ScenarioError` with one line `file: key: problem` (unknown key, wrong type, value out of
range, a bad file it names); errors of the files it refers to (vehicle, gains, waypoints) are quoted after the key.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

from offboard.controllers.registry import SHIPPED
from offboard.flight.core.flight_types import Cause
from sitl_plant.config import ConfigError, Physics, config_from_dict, section
from sitl_plant.disturbances import Disturbance, disturbance_from_dict
from sitl_plant.impairments import LinkImpairments
from sitl_plant.sensors import ImuNoise
from sitl_plant.uncertainty import UNCERTAIN_NAMES, apply_uncertainty, sample_uncertainty
from sitl_plant.vehicle.params import ParamsError, VehicleParams, load_vehicle
from sitl_plant.vehicle.tomlfile import number_in, read_toml

KINDS = ("flight", "sweep")
CLOCKS = ("lockstep", "realtime")
SETPOINT_MODES = ("actuator", "rates")
CONTROLLER_NAMES = tuple(SHIPPED)          # the registry's; plugins (MODULE:NAME, entry points) too, checked on load
# signal -> (metric prefix of offboard.sim.simulate / offboard.flight.core.summary, unit)
SIGNALS = {"position": ("pos", "m"), "velocity": ("vel", "m/s"), "attitude": ("att", "deg"),
           "rates": ("rate", "rad/s")}
STATS = ("rms", "max")
# how a MAVLink flight can end (scenarios.flight): the app's causes, plus the injected fault
APP_OUTCOMES = (*(cause.name.lower() for cause in Cause), "stream_stopped")
SWEEP_STARTS = ("on_trajectory", "ground")
DISTURBANCE_SETTINGS = ("off", "on")
MAX_DURATION_S = 600.0
DEFAULT_DURATION_S = 30.0    # for a trajectory without an end (the app's default too)
PHYSICS_DT_S = Physics().dt_s         # the plant's RK4 step: the control period must be a whole number of them
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class ScenarioError(ValueError):
    """A scenario file, key or value is wrong; the message is one line `file: key: problem`."""


@dataclass(frozen=True)
class Uncertainty:
    level: float | dict[str, float] = 0.0      # sampled: delta ~ distribution within +-level (per parameter)
    distribution: str = "uniform"
    deltas: dict[str, float] = field(default_factory=dict)   # fixed deltas, applied after the sampled ones
    seed: int | None = None                    # default: the scenario's seed


@dataclass(frozen=True)
class ErrorCriterion:
    """An RMS or max tracking error over a window of trajectory time (0 = end of the take-off)."""

    signal: str                                # a key of SIGNALS
    stat: str                                  # "rms" | "max"
    window_s: tuple[float, float]
    max: float | None = None                   # pass if measured <= max (the window must have been reached)
    min: float | None = None                   # pass if measured >= min ("diverges as expected")

    @property
    def metric(self) -> str:
        """The metric name of offboard.sim.simulate ("pos_rms_m")."""
        prefix, unit = SIGNALS[self.signal]
        return f"{prefix}_{self.stat}_{unit}"

    @property
    def label(self) -> str:
        a, b = self.window_s
        return f"{self.signal} {self.stat} {a:g}-{b:g} s"


@dataclass(frozen=True)
class Criteria:
    errors: tuple[ErrorCriterion, ...] = ()
    max_saturation_s: float | None = None      # mixer saturated at most this long (take-off + trajectory)
    land_and_disarm: bool | None = None        # true: must end on the ground and disarmed
    failsafe: bool | None = None               # true: must trigger the vehicle's failsafe; false: must not
    diverged: bool | None = None               # true: must diverge; false: must not
    app_exit: tuple[str, ...] = ("done",)      # the app's outcome must be one of these


@dataclass(frozen=True)
class Sweep:
    """The grid of the paper's comparison (kind = "sweep")."""

    controllers: tuple[str, ...] = CONTROLLER_NAMES
    levels: tuple[float, ...] = (0.0, 0.05, 0.10, 0.15)
    disturbance: tuple[str, ...] = DISTURBANCE_SETTINGS     # "on" = the scenario's [disturbance]
    seeds: int = 10                                          # seeds seed .. seed + seeds - 1
    start: str = "on_trajectory"
    windows_s: tuple[tuple[float, float], ...] = ((5.0, 15.0), (15.0, 30.0))
    gains: dict[str, str] = field(default_factory=dict)     # controller -> gain file (default: its own)


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str                                # the file, for messages
    base_dir: Path                             # relative paths in the file are relative to this
    description: str = ""
    kind: str = "flight"
    seed: int = 0
    vehicle: str = "os4"
    trajectory: str = ""
    duration_s: float = 30.0
    clock: str = "lockstep"
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    controller: str = "amrise"
    gains: str | None = None                   # resolved path or shipped name; None: the controller's own
    gain_overrides: dict[str, object] = field(default_factory=dict)
    setpoint_mode: str = "actuator"
    rate_hz: float = 250.0
    disturbance: dict = field(default_factory=dict)          # the table as written (d1, d2)
    sensors: dict = field(default_factory=dict)              # ImuNoise fields as written
    link: dict = field(default_factory=dict)                 # LinkImpairments fields as written
    failsafe: dict = field(default_factory=dict)
    px4_params: dict[str, float] = field(default_factory=dict)
    stop_setpoints_at_s: float | None = None
    criteria: Criteria = field(default_factory=Criteria)
    sweep: Sweep | None = None

    # --- what the runs need ------------------------------------------------------------------------------------
    def nominal_params(self) -> VehicleParams:
        return load_vehicle(self.vehicle)

    @property
    def uncertainty_seed(self) -> int:
        return self.seed if self.uncertainty.seed is None else self.uncertainty.seed

    def true_deltas(self) -> dict[str, float]:
        """The plant's deltas: the level sampled with the uncertainty seed, then the fixed deltas on top."""
        u = self.uncertainty
        _, sampled = sample_uncertainty(self.nominal_params(), u.level, 1, self.uncertainty_seed, u.distribution)
        deltas = dict(zip(UNCERTAIN_NAMES, (float(d) for d in sampled[0])))
        for name, d in u.deltas.items():      # nominal x (1 + a) x (1 + b): fixed deltas compose multiplicatively
            deltas[name] = (1.0 + deltas[name]) * (1.0 + d) - 1.0
        return deltas

    def true_params(self) -> VehicleParams:
        return apply_uncertainty(self.nominal_params(), self.true_deltas())

    def disturbance_model(self) -> Disturbance:
        return disturbance_from_dict(self.disturbance, self.source, "disturbance.")

    def to_dict(self) -> dict:
        """Every value, defaults included, JSON-ready (the `scenario` of result.json)."""
        out = asdict(self)
        out["base_dir"] = str(self.base_dir)
        return out


def scenario_from_resolved(d: dict) -> Scenario:
    """The inverse of `Scenario.to_dict` (JSON lists back to tuples): how the runner hands the flight process the
    scenario it validated, so what flies is what result.json records."""
    d = dict(d)
    d["base_dir"] = Path(d["base_dir"])
    d["uncertainty"] = Uncertainty(**d["uncertainty"])
    c = dict(d["criteria"])
    c["errors"] = tuple(ErrorCriterion(**{**e, "window_s": tuple(e["window_s"])}) for e in c["errors"])
    c["app_exit"] = tuple(c["app_exit"])
    d["criteria"] = Criteria(**c)
    if d.get("sweep") is not None:
        sw = dict(d["sweep"])
        for key in ("controllers", "levels", "disturbance"):
            sw[key] = tuple(sw[key])
        sw["windows_s"] = tuple(tuple(w) for w in sw["windows_s"])
        d["sweep"] = Sweep(**sw)
    return Scenario(**d)


# --- reading helpers -------------------------------------------------------------------------------------------
class _Reader:
    """Typed access to one TOML table; every error names `source` and the full key."""

    def __init__(self, data: object, source: str, prefix: str, known: tuple[str, ...]):
        self.source, self.prefix = source, prefix
        if not isinstance(data, dict):
            raise self.error("", f"expected a table, got {data!r}")
        unknown = [k for k in data if k not in known]
        if unknown:
            raise self.error(unknown[0], f"unknown key (known: {', '.join(known)})")
        self.data = data

    def key(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix and key else (self.prefix or key)

    def error(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.key(key)}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.data

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str | None:
        if key not in self.data:
            return default
        value = self.data[key]
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def boolean(self, key: str) -> bool | None:
        if key not in self.data:
            return None
        value = self.data[key]
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def integer(self, key: str, default: int | None, lo: int = 0, hi: int = 2 ** 63 - 1) -> int | None:
        if key not in self.data:
            return default
        value = self.data[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if not lo <= value <= hi:
            raise self.error(key, f"must be in [{lo}, {hi}], got {value!r}")
        return value

    def number(self, key: str, default: float | None, lo: float = -math.inf, hi: float = math.inf,
               strict_lo: bool = False) -> float | None:
        if key not in self.data:
            return default
        return number_in(self.data[key], lo, hi, strict_lo, lambda p: self.error(key, p))

    def table(self, key: str) -> dict:
        value = self.data.get(key, {})
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {value!r}")
        return value


def _numbers(r: _Reader, key: str, count: int | None, lo: float, hi: float) -> tuple[float, ...] | None:
    if not r.has(key):
        return None
    value = r.data[key]
    if not isinstance(value, list) or (count is not None and len(value) != count) or not value:
        what = f"a list of {count} numbers" if count is not None else "a non-empty list of numbers"
        raise r.error(key, f"expected {what}, got {value!r}")
    return tuple(number_in(v, lo, hi, False, lambda p, i=i: r.error(f"{key}[{i}]", p)) for i, v in enumerate(value))


def _strings(r: _Reader, key: str, choices: tuple[str, ...] | None) -> tuple[str, ...] | None:
    if not r.has(key):
        return None
    value = r.data[key]
    if not isinstance(value, list) or not value:
        raise r.error(key, f"expected a non-empty list of strings, got {value!r}")
    for i, item in enumerate(value):
        if not isinstance(item, str) or (choices is not None and item not in choices):
            want = "a string" if choices is None else f"one of {', '.join(map(repr, choices))}"
            raise r.error(f"{key}[{i}]", f"expected {want}, got {item!r}")
    if len(set(value)) != len(value):
        raise r.error(key, f"lists an entry twice: {value!r}")
    return tuple(value)


def _local(base_dir: Path, text: str) -> str:
    """A file path relative to the scenario file, or a shipped name (no suffix, no directory) unchanged."""
    path = Path(text)
    if path.suffix != ".toml" and path.parent == Path("."):
        return text
    return str(path if path.is_absolute() else (base_dir / path).resolve())


# --- sections --------------------------------------------------------------------------------------------------
_TOP = ("name", "description", "kind", "seed", "vehicle", "trajectory", "duration_s", "clock", "uncertainty",
        "controller", "setpoints", "disturbance", "sensors", "link", "failsafe", "px4_params", "faults", "criteria",
        "sweep")


def _uncertainty(data: object, source: str) -> Uncertainty:
    r = _Reader(data, source, "uncertainty", ("level", "distribution", "deltas", "seed"))
    level: float | dict[str, float] = 0.0
    if r.has("level") and isinstance(r.data["level"], dict):
        per = _Reader(r.data["level"], source, "uncertainty.level", UNCERTAIN_NAMES)
        level = {k: per.number(k, 0.0, 0.0, 0.99) for k in per.data}
    else:
        level = r.number("level", 0.0, 0.0, 0.99)
    fixed = _Reader(r.table("deltas"), source, "uncertainty.deltas", UNCERTAIN_NAMES)
    deltas = {k: fixed.number(k, 0.0, -0.99, 10.0) for k in fixed.data}
    return Uncertainty(level=level, distribution=r.string("distribution", "uniform", ("uniform", "truncnormal")),
                       deltas=deltas, seed=r.integer("seed", None))


def _controller(data: object, source: str, base_dir: Path) -> tuple[str, str | None, dict]:
    """[controller] name, gains, set; or `controller = "NAME"` (a shipped name, an entry point, MODULE:NAME)."""
    if isinstance(data, str):
        data = {"name": data}
    r = _Reader(data, source, "controller", ("name", "gains", "set"))
    name = _controller_name(base_dir, r.string("name", "amrise"))
    gains = r.string("gains")
    overrides = r.table("set")
    for key, value in overrides.items():
        if isinstance(value, (dict, list)):
            raise r.error(f"set.{key}", f"expected a number, boolean or string, got {value!r}")
    return name, None if gains is None else _local(base_dir, gains), dict(overrides)


def _controller_name(base_dir: Path, name: str) -> str:
    """A plugin's `FILE.py:NAME` with FILE relative to the scenario file; any other name unchanged (it is resolved
    and checked with the vehicle, `_check_controllers`)."""
    module, sep, attr = name.rpartition(":")
    if sep and module.endswith(".py") and not Path(module).is_absolute():
        return f"{(base_dir / module).resolve()}:{attr}"
    return name


def _setpoints(data: object, source: str) -> tuple[str, float]:
    r = _Reader(data, source, "setpoints", ("mode", "rate_hz"))
    rate = r.number("rate_hz", 250.0, 1.0, 1.0 / PHYSICS_DT_S)
    steps = 1.0 / (rate * PHYSICS_DT_S)
    if abs(steps - round(steps)) > 1e-9 * steps:
        raise r.error("rate_hz", f"the control period must be a whole number of {PHYSICS_DT_S * 1e3:g} ms physics "
                                 f"steps (e.g. 1000, 500, 250, 200, 100 Hz), got {rate:g}")
    return r.string("mode", "actuator", SETPOINT_MODES), rate


def _plant_tables(data: dict, source: str) -> tuple[dict, dict, dict, dict]:
    """[sensors], [link], [failsafe], [px4_params]: typed by the plant's own dataclasses, ranges by its checks."""
    sensors = data.get("sensors", {})
    link = data.get("link", {})
    failsafe = data.get("failsafe", {})
    params = data.get("px4_params", {})
    try:
        section(ImuNoise, sensors, source, "sensors")
        section(LinkImpairments, link, source, "link")
        config_from_dict({"imu": sensors, "link": link, "failsafe": failsafe, "params": params}, source)
    except ConfigError as exc:
        # the plant names its own tables; give the scenario's names back
        text = str(exc).removeprefix(f"{source}: ")
        for plant_key, ours in (("imu.", "sensors."), ("params.", "px4_params.")):
            if text.startswith(plant_key):
                text = ours + text.removeprefix(plant_key)
        raise ScenarioError(f"{source}: {text}") from None
    return dict(sensors), dict(link), dict(failsafe), {k: float(v) for k, v in params.items()}


def _error_criterion(data: object, source: str, key: str, duration_s: float) -> ErrorCriterion:
    r = _Reader(data, source, key, ("signal", "stat", "window_s", "max", "min"))
    signal = r.string("signal", None, tuple(SIGNALS))
    if signal is None:
        raise r.error("signal", f"missing (one of {', '.join(SIGNALS)})")
    window = _numbers(r, "window_s", 2, 0.0, duration_s)
    if window is None:
        raise r.error("window_s", "missing ([start, end] in seconds of trajectory time)")
    if not window[0] < window[1]:
        raise r.error("window_s", f"start must be before end, got {list(window)}")
    bound_max, bound_min = r.number("max", None, 0.0), r.number("min", None, 0.0)
    if bound_max is None and bound_min is None:
        raise r.error("max", "missing: give max (or min, for an error that must be at least that large)")
    return ErrorCriterion(signal=signal, stat=r.string("stat", "rms", STATS), window_s=window, max=bound_max,
                          min=bound_min)


def _criteria(data: object, source: str, duration_s: float, kind: str) -> Criteria:
    if kind == "sweep":         # a sweep has one criterion: whether any of its vehicles may diverge
        return Criteria(diverged=_Reader(data, source, "criteria", ("diverged",)).boolean("diverged"))
    r = _Reader(data, source, "criteria", ("error", "max_saturation_s", "land_and_disarm", "failsafe", "diverged",
                                           "app_exit"))
    entries = r.data.get("error", [])
    if isinstance(entries, dict):
        entries = [entries]
    if not isinstance(entries, list):
        raise r.error("error", f"expected a list of tables ([[criteria.error]]), got {entries!r}")
    errors = tuple(_error_criterion(e, source, f"criteria.error[{i}]", duration_s) for i, e in enumerate(entries))
    return Criteria(errors=errors, max_saturation_s=r.number("max_saturation_s", None, 0.0),
                    land_and_disarm=r.boolean("land_and_disarm"), failsafe=r.boolean("failsafe"),
                    diverged=r.boolean("diverged"), app_exit=_strings(r, "app_exit", APP_OUTCOMES) or ("done",))


def _sweep(data: object, source: str, base_dir: Path, duration_s: float) -> Sweep:
    r = _Reader(data, source, "sweep", ("controllers", "levels", "disturbance", "seeds", "start", "windows_s",
                                        "gains"))
    windows = r.data.get("windows_s", [[5.0, 15.0], [15.0, 30.0]])
    if not isinstance(windows, list) or not windows:
        raise r.error("windows_s", f"expected a list of [start, end] pairs, got {windows!r}")
    checked = []
    for i, w in enumerate(windows):
        pair = _numbers(_Reader({"w": w}, source, f"sweep.windows_s[{i}]", ("w",)), "w", 2, 0.0, duration_s)
        if not pair[0] < pair[1]:
            raise r.error(f"windows_s[{i}]", f"start must be before end, got {w!r}")
        checked.append(pair)
    gains = _Reader(r.table("gains"), source, "sweep.gains", CONTROLLER_NAMES)
    levels = _numbers(r, "levels", None, 0.0, 0.99) or Sweep.levels
    listed = _strings(r, "controllers", None)
    return Sweep(controllers=tuple(_controller_name(base_dir, c) for c in listed) if listed else CONTROLLER_NAMES,
                 levels=levels,
                 disturbance=_strings(r, "disturbance", DISTURBANCE_SETTINGS) or DISTURBANCE_SETTINGS,
                 seeds=r.integer("seeds", 10, 1, 10_000), start=r.string("start", "on_trajectory", SWEEP_STARTS),
                 windows_s=tuple(checked), gains={k: _local(base_dir, gains.string(k)) for k in gains.data})


def _faults(data: object, source: str, duration_s: float) -> float | None:
    r = _Reader(data, source, "faults", ("stop_setpoints_at_s",))
    return r.number("stop_setpoints_at_s", None, 0.0, duration_s, strict_lo=True)


# --- the whole file --------------------------------------------------------------------------------------------
def scenario_from_dict(data: dict, source: str, base_dir: Path = Path("."), default_name: str = "scenario"
                       ) -> Scenario:
    """Validate a parsed scenario file; every reference (vehicle, gains, trajectory, disturbance) is loaded once
    here so a bad one fails now, with its key, and not in the middle of a run."""
    r = _Reader(data, source, "", _TOP)
    name = r.string("name", default_name)
    if not _NAME.match(name):
        raise r.error("name", f"use letters, digits, '_' and '-' only (it names the run folder), got {name!r}")
    kind = r.string("kind", "flight", KINDS)
    vehicle = _local(base_dir, r.string("vehicle", "os4"))
    nominal = _load(source, "vehicle", lambda: load_vehicle(vehicle))
    trajectory = r.string("trajectory")
    if trajectory is None:
        raise r.error("trajectory", "missing (e.g. \"helix:z=2\", \"hover\", \"minsnap:files/square.toml\")")
    trajectory = _trajectory_spec(trajectory, base_dir)
    traj = _load(source, "trajectory", lambda: _build_trajectory(trajectory, takeoff=kind == "flight"))
    finite = traj.duration_s is not None and math.isfinite(traj.duration_s)
    duration = r.number("duration_s", traj.duration_s if finite else DEFAULT_DURATION_S, 0.0, MAX_DURATION_S,
                        strict_lo=True)
    raw = data.get("controller") if isinstance(data, dict) else None
    controller, gains, overrides = _controller(raw if isinstance(raw, str) else r.table("controller"), source,
                                               base_dir)
    mode, rate = _setpoints(r.table("setpoints"), source)
    sensors, link, failsafe, px4_params = _plant_tables(data, source)
    scenario = Scenario(
        name=name, source=source, base_dir=base_dir, description=r.string("description", ""), kind=kind,
        seed=r.integer("seed", 0), vehicle=vehicle, trajectory=trajectory, duration_s=duration,
        clock=r.string("clock", "lockstep", CLOCKS), uncertainty=_uncertainty(r.table("uncertainty"), source),
        controller=controller, gains=gains, gain_overrides=overrides, setpoint_mode=mode, rate_hz=rate,
        disturbance=r.table("disturbance"), sensors=sensors, link=link, failsafe=failsafe, px4_params=px4_params,
        stop_setpoints_at_s=_faults(r.table("faults"), source, duration),
        criteria=_criteria(r.table("criteria"), source, duration, kind),
        sweep=_sweep(r.table("sweep"), source, base_dir, duration) if kind == "sweep" else None)
    _check_kind(scenario, r)
    _load(source, "disturbance", scenario.disturbance_model)
    _load(source, "uncertainty", scenario.true_params)
    _check_controllers(scenario, nominal)
    return scenario


def _load(source: str, key: str, fn):
    """Run a loader of another package; its one-line error becomes `source: key: its message`."""
    from offboard.controllers.gains import GainsError
    from offboard.controllers.registry import UnknownControllerError
    from offboard.trajectories.common import TrajectoryError
    try:
        return fn()
    except (ParamsError, GainsError, TrajectoryError, UnknownControllerError, ConfigError) as exc:
        message = str(exc).removeprefix(f"{source}: ")
        if message.startswith((f"{key}.", f"{key}[", f"{key}:")):   # the loader named our key (disturbances)
            raise ScenarioError(f"{source}: {message}") from None
        raise ScenarioError(f"{source}: {key}: {message}") from None


def _trajectory_spec(spec: str, base_dir: Path) -> str:
    kind, sep, rest = spec.strip().partition(":")
    if kind == "minsnap" and rest:
        return f"minsnap:{_local(base_dir, rest)}"
    return spec.strip()


def _build_trajectory(spec: str, takeoff: bool):
    from offboard.trajectories.segments import WithTakeoff
    from offboard.trajectories.spec import from_spec
    traj = from_spec(spec)
    if takeoff:
        WithTakeoff(traj)          # a flight starts on the ground: refuse now what a take-off cannot reach
    return traj


def _check_kind(s: Scenario, r: _Reader) -> None:
    if s.kind == "sweep":
        for key in ("faults", "link", "failsafe", "px4_params", "controller", "setpoints", "clock", "sensors",
                    "uncertainty"):
            if r.has(key):
                raise r.error(key, "not used by a sweep (it runs in-process; [sweep] lists the controllers)")
        if s.sweep.start == "ground":
            _load(s.source, "trajectory", lambda: _build_trajectory(s.trajectory, takeoff=True))
    elif r.has("sweep"):
        raise r.error("sweep", "only for kind = \"sweep\"")
    if s.stop_setpoints_at_s is not None and s.clock != "lockstep":
        raise r.error("faults.stop_setpoints_at_s", "needs clock = \"lockstep\" (the stop is placed in "
                                                    "simulated time)")


def _check_controllers(s: Scenario, nominal: VehicleParams) -> None:
    from offboard.controllers.registry import controller_info, make_controller
    if s.kind == "sweep":
        for i, name in enumerate(s.sweep.controllers):
            _load(s.source, f"sweep.controllers[{i}]", lambda: controller_info(name))
            _load(s.source, f"sweep.gains.{name}", lambda: make_controller(name, nominal, s.sweep.gains.get(name)))
        return
    _load(s.source, "controller", lambda: make_controller(s.controller, nominal, s.gains, **s.gain_overrides))


# --- files -----------------------------------------------------------------------------------------------------
def load_scenario(path: str | Path) -> Scenario:
    """Read and validate one scenario file; ScenarioError names the file and the key."""
    path = Path(path)
    data, source = read_toml(path, ScenarioError)
    return scenario_from_dict(data, source, path.parent.resolve(), path.stem)


def shipped_dir() -> Path:
    return Path(str(resources.files("scenarios")))


def shipped_scenarios() -> list[Path]:
    """The scenario files shipped in the package (scenarios/*.toml), by name."""
    return sorted(shipped_dir().glob("*.toml"))


def find_scenario(name_or_path: str) -> Path:
    """A path as given, or the shipped scenario of that name ("hover_gust")."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.parent != Path("."):
        return path
    shipped = shipped_dir() / f"{name_or_path}.toml"
    if not shipped.is_file():
        names = ", ".join(p.stem for p in shipped_scenarios())
        raise ScenarioError(f"{name_or_path}: no such file or shipped scenario (shipped: {names})")
    return shipped
