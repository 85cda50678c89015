"""The plant's configuration: one TOML file (`--config`) and command-line flags on top, validated on load.

File layout (every table and key optional; docs/sitl-plant.md has a commented example):

    vehicle = "os4"                 # shipped name or parameter file (relative to this file)
    seed = 0                        # master seed: uncertainty sample, sensor noise, link impairments
    [uncertainty]                   # true = nominal x (1 + delta)
    level = 0.1                     # one fraction for all, or a table {mass = 0.1, ...}; sampled with `seed`
    distribution = "uniform"        # or "truncnormal"
    deltas = {mass = 0.1}           # fixed deltas instead of (or on top of) a sampled level
    [disturbance]                   # sitl_plant.disturbances.disturbance_from_dict: d1 = [...], d2 = [...]
    [initial]  position_enu_m = [0, 0, 0], yaw_rad = 0
    [home]     lat_deg, lon_deg, alt_amsl_m (PX4 SITL's default home)
    [imu]      sitl_plant.sensors.ImuNoise fields
    [link]     sitl_plant.impairments.LinkImpairments fields
    [failsafe] action = "land" | "hold" | "position" | "disarm", hold_delay_s, offboard_loss_timeout_s
    [params]   PX4 parameters by name, e.g. MPC_LAND_SPEED = 0.5 (sitl_plant.params_protocol)
    [lockstep] enabled, period_s, timeout_s
    [mavlink]  bind_host, remote_host, offboard_port, offboard_remote_port, gcs_port, gcs_remote_port, gcs,
               open_gcs_link, gcs_read_only, offboard_latch_first, signing_key (a file)
    [physics]  dt_s
    [faults]   motor_effectiveness, motor_fault_t0_s, [[faults.sensor]] (sitl_plant.faults: injected faults, tests)
    cpu = 0                         # pin the process to this CPU (os.sched_setaffinity); unset: no pinning
    rt_priority = 10                # run under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE); unset: no

Errors are `ConfigError("file: key: problem")`, one line.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavlink_bridge import px4
from sitl_plant.commander import FailsafeAction
from sitl_plant.disturbances import Disturbance, disturbance_from_dict
from sitl_plant.faults import FaultError, Faults, faults_from_dict
from sitl_plant.impairments import LinkImpairments
from sitl_plant.sensors import ImuNoise
from sitl_plant.uncertainty import DISTRIBUTIONS, apply_uncertainty, sample_uncertainty
from sitl_plant.vehicle.params import DEFAULT_VEHICLE, ParamsError, VehicleParams, load_vehicle
from sitl_plant.vehicle.tomlfile import read_toml


class ConfigError(ValueError):
    """A configuration file, key or flag is wrong; the message is one line `source: key: problem`."""


@dataclass(frozen=True)
class UncertaintyConfig:
    level: float | dict[str, float] = 0.0     # sampled around nominal with the seed (0: exactly nominal)
    distribution: str = "uniform"
    deltas: dict[str, float] = field(default_factory=dict)   # fixed deltas, applied after the sampled ones
    seed: int | None = None                   # default: the master seed


@dataclass(frozen=True)
class InitialState:
    position_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # on the ground at the origin
    yaw_rad: float = 0.0                      # ENU yaw (0 = nose East)


@dataclass(frozen=True)
class Home:
    """PX4 SITL's default home (ROMFS init.d-posix: PX4_HOME_LAT/LON/ALT), where NED (0, 0, 0) is."""
    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0


@dataclass(frozen=True)
class Failsafe:
    action: str = "land"                      # COM_OBL_RC_ACT
    hold_delay_s: float = 0.0                 # COM_FAIL_ACT_T
    offboard_loss_timeout_s: float = px4.COM_OF_LOSS_T_S   # COM_OF_LOSS_T


FAILSAFE_ACTIONS = {"land": FailsafeAction.LAND, "hold": FailsafeAction.HOLD,
                    "position": FailsafeAction.POSITION, "disarm": FailsafeAction.DISARM}


@dataclass(frozen=True)
class Lockstep:
    enabled: bool = False
    period_s: float = 0.004                   # simulated time per setpoint (docs/lockstep.md)
    timeout_s: float = 0.5                    # wall time without setpoints before falling back to real time


@dataclass(frozen=True)
class MavlinkConfig:
    bind_host: str = "127.0.0.1"              # loopback only by default; "0.0.0.0" to listen on every interface
    remote_host: str = "127.0.0.1"            # where the first datagrams go (PX4: 127.0.0.1)
    offboard_port: int = px4.OFFBOARD_LOCAL_PORT
    offboard_remote_port: int = px4.OFFBOARD_REMOTE_PORT
    gcs_port: int = px4.GCS_LOCAL_PORT
    gcs_remote_port: int = px4.GCS_REMOTE_PORT
    gcs: bool = True                          # open the ground-station link too
    # Flight-critical input (setpoints, arming, modes, PARAM_SET) on the ground-station link only from
    # remote_host:gcs_remote_port (docs/security.md, "Plant links"); true takes it from whoever latched the link.
    open_gcs_link: bool = False
    # No flight-critical input on the ground-station link from anyone, its configured peer included: telemetry and
    # parameter reads only (`offboard demo` and `scenarios run`, which need no ground station, start it so).
    gcs_read_only: bool = False
    # The offboard link talks to remote_host:offboard_remote_port only (pinned, issue 28); true: PX4's rule, the
    # first sender owns it (a client on a port the plant was not told, e.g. `offboard --connect udpout:...`).
    offboard_latch_first: bool = False
    signing_key: str | None = None            # path of a 32-byte (raw or hex) key file


@dataclass(frozen=True)
class Physics:
    dt_s: float = 1e-3                        # RK4 step [s]


@dataclass(frozen=True)
class PlantConfig:
    vehicle: str = DEFAULT_VEHICLE
    seed: int = 0
    cpu: int | None = None
    rt_priority: int | None = None            # SCHED_FIFO priority (real-time mode under load); None: normal
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    disturbance: Disturbance = field(default_factory=Disturbance)
    initial: InitialState = field(default_factory=InitialState)
    home: Home = field(default_factory=Home)
    imu: ImuNoise = field(default_factory=ImuNoise)
    link: LinkImpairments = field(default_factory=LinkImpairments)
    failsafe: Failsafe = field(default_factory=Failsafe)
    params: dict[str, float] = field(default_factory=dict)
    lockstep: Lockstep = field(default_factory=Lockstep)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    physics: Physics = field(default_factory=Physics)
    faults: Faults = field(default_factory=Faults)
    source: str = "<defaults>"                # the file it came from, for error messages
    base_dir: Path = Path(".")                # relative paths in the file are relative to this

    def seeds(self) -> dict[str, int]:
        """Independent seeds derived from the master seed (numpy SeedSequence), one per random component."""
        children = np.random.SeedSequence(self.seed).spawn(3)
        names = ("uncertainty", "sensors", "link")
        seeds = {name: int(child.generate_state(1)[0]) for name, child in zip(names, children)}
        if self.uncertainty.seed is not None:
            seeds["uncertainty"] = self.uncertainty.seed
        return seeds

    def nominal_params(self) -> VehicleParams:
        path = Path(self.vehicle)
        if path.suffix == ".toml" and not path.is_absolute():
            path = self.base_dir / path
        return _params_or_config_error(lambda: load_vehicle(path if path.suffix == ".toml" else self.vehicle),
                                       self.source, "vehicle")

    def true_params(self) -> VehicleParams:
        """The plant's true parameters: nominal, sampled uncertainty, then the fixed deltas."""
        u = self.uncertainty
        params = self.nominal_params()
        if u.level:
            samples, _ = _params_or_config_error(lambda: sample_uncertainty(params, u.level, 1,
                                                                            self.seeds()["uncertainty"],
                                                                            u.distribution), self.source, "uncertainty")
            params = samples[0]
        if u.deltas:
            params = _params_or_config_error(lambda: apply_uncertainty(params, u.deltas), self.source, "uncertainty")
        return params

    @property
    def failsafe_action(self) -> FailsafeAction:
        return FAILSAFE_ACTIONS[self.failsafe.action]


def _params_or_config_error(fn, source: str | None = None, key: str = ""):
    """fn(); its ParamsError as a ConfigError, prefixed with `source: key:` when `source` is a file (a vehicle
    file's own errors name the vehicle file; from a configuration file both are named)."""
    try:
        return fn()
    except ParamsError as exc:
        message = str(exc)
        if source is not None and source not in _NOT_FILES and not message.startswith(f"{source}:"):
            message = f"{source}: {key}: {message}"
        raise ConfigError(message) from None


_NOT_FILES = ("<defaults>", "<dict>", "command line")


# --- loading -------------------------------------------------------------------------------------------------
_SECTIONS = {"initial": InitialState, "home": Home, "imu": ImuNoise, "link": LinkImpairments,
             "failsafe": Failsafe, "lockstep": Lockstep, "mavlink": MavlinkConfig, "physics": Physics}
_TOP_SCALARS = {"vehicle": str, "seed": int, "cpu": int, "rt_priority": int}


def load_config(path: str | Path) -> PlantConfig:
    """Read and validate a configuration file; ConfigError names the file and the key."""
    path = Path(path)
    data, source = read_toml(path, ConfigError)
    return config_from_dict(data, source, path.parent)


def config_from_dict(data: dict, source: str = "<dict>", base_dir: Path = Path(".")) -> PlantConfig:
    known = set(_SECTIONS) | set(_TOP_SCALARS) | {"uncertainty", "disturbance", "params", "faults"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: {unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    values: dict = {"source": source, "base_dir": base_dir}
    for key, typ in _TOP_SCALARS.items():
        if key in data:
            values[key] = _value(data[key], typ, source, key)
    for key, cls in _SECTIONS.items():
        if key in data:
            values[key] = section(cls, data[key], source, key)
    if "uncertainty" in data:
        values["uncertainty"] = _uncertainty(data["uncertainty"], source)
    if "disturbance" in data:
        values["disturbance"] = _params_or_config_error(
            lambda: disturbance_from_dict(data["disturbance"], source, "disturbance."))
    if "params" in data:
        values["params"] = _px4_params(data["params"], source)
    if "faults" in data:
        try:
            values["faults"] = faults_from_dict(data["faults"], source)
        except FaultError as exc:
            raise ConfigError(str(exc)) from None
    config = PlantConfig(**values)
    check(config)
    return config


def section(cls, data: object, source: str, prefix: str):
    """A frozen dataclass from a TOML table: every key must be a field, every value of the field's type."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{source}: {prefix}.{unknown[0]}: unknown key (known: {', '.join(names)})")
    return cls(**{k: _value(v, hints[k], source, f"{prefix}.{k}") for k, v in data.items()})


def _value(value: object, typ, source: str, key: str):
    """Check one TOML value against a type hint (float, int, bool, str, Optional, tuple of 3 floats)."""
    args = typing.get_args(typ)
    if type(None) in args:                                        # X | None: None is TOML's absence
        typ = next(a for a in args if a is not type(None))
        args = typing.get_args(typ)
    if typing.get_origin(typ) is tuple:
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{source}: {key}: expected a list of {len(args)} numbers, got {value!r}")
        return tuple(_value(v, a, source, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key}: expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {key}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{source}: {key}: expected a finite number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"config: no validator for {typ!r}")


def _uncertainty(data: object, source: str) -> UncertaintyConfig:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: uncertainty: expected a table, got {data!r}")
    names = [f.name for f in dataclasses.fields(UncertaintyConfig)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{source}: uncertainty.{unknown[0]}: unknown key (known: {', '.join(names)})")
    level = data.get("level", 0.0)
    if isinstance(level, dict):
        level = {k: _value(v, float, source, f"uncertainty.level.{k}") for k, v in level.items()}
    else:
        level = _value(level, float, source, "uncertainty.level")
    deltas = data.get("deltas", {})
    if not isinstance(deltas, dict):
        raise ConfigError(f"{source}: uncertainty.deltas: expected a table, got {deltas!r}")
    deltas = {k: _value(v, float, source, f"uncertainty.deltas.{k}") for k, v in deltas.items()}
    seed = _value(data["seed"], int, source, "uncertainty.seed") if "seed" in data else None
    dist = _value(data.get("distribution", "uniform"), str, source, "uncertainty.distribution")
    return UncertaintyConfig(level=level, distribution=dist, deltas=deltas, seed=seed)


def _px4_params(data: object, source: str) -> dict[str, float]:
    from sitl_plant.params_protocol import PARAM_SPECS  # the table of parameters the plant has
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: params: expected a table, got {data!r}")
    out = {}
    for name, value in data.items():
        spec = PARAM_SPECS.get(name)
        if spec is None:
            raise ConfigError(f"{source}: params.{name}: unknown parameter (see `sitl-plant --list-params`)")
        problem = spec.problem(value)
        if problem:
            raise ConfigError(f"{source}: params.{name}: {problem}")
        out[name] = float(value)
    return out


def check(config: PlantConfig) -> None:
    """Cross-field rules that a type check cannot see; raises ConfigError naming the key."""
    src = config.source
    rules = [
        (config.failsafe.action in FAILSAFE_ACTIONS, "failsafe.action",
         f"expected one of {', '.join(FAILSAFE_ACTIONS)}, got {config.failsafe.action!r}"),
        (0.0 <= config.failsafe.hold_delay_s <= 300.0, "failsafe.hold_delay_s", "must be in [0, 300] s"),
        (0.0 < config.failsafe.offboard_loss_timeout_s <= 60.0, "failsafe.offboard_loss_timeout_s",
         "must be in (0, 60] s (COM_OF_LOSS_T)"),
        (config.uncertainty.distribution in DISTRIBUTIONS, "uncertainty.distribution",
         f"expected one of {', '.join(DISTRIBUTIONS)}"),
        (0.0 < config.lockstep.period_s <= 0.1, "lockstep.period_s", "must be in (0, 0.1] s"),
        (0.0 < config.lockstep.timeout_s <= 60.0, "lockstep.timeout_s", "must be in (0, 60] s"),
        (0.0 < config.physics.dt_s <= 0.01, "physics.dt_s", "must be in (0, 0.01] s"),
        (config.cpu is None or config.cpu >= 0, "cpu", "must be a CPU number >= 0"),
        (config.seed >= 0, "seed", f"must be >= 0 (a numpy seed), got {config.seed}"),
        (config.uncertainty.seed is None or config.uncertainty.seed >= 0, "uncertainty.seed",
         f"must be >= 0 (a numpy seed), got {config.uncertainty.seed}"),
        (config.rt_priority is None or 1 <= config.rt_priority <= 99, "rt_priority", "must be in 1..99"),
    ]
    _raise_first(rules, src)                  # dt_s is valid from here on: the next rule divides by it
    rules = []
    period_steps = config.lockstep.period_s / config.physics.dt_s
    rules.append((abs(period_steps - round(period_steps)) < 1e-9 * max(1.0, period_steps), "lockstep.period_s",
                  f"must be a whole number of physics steps ({config.physics.dt_s:g} s)"))
    m = config.mavlink
    rules.append((not (m.open_gcs_link and m.gcs_read_only), "mavlink.gcs_read_only",
                  "cannot go with open_gcs_link (one opens the ground-station link, the other closes it)"))
    for key in ("offboard_port", "offboard_remote_port", "gcs_port", "gcs_remote_port"):
        rules.append((1 <= getattr(m, key) <= 65535, f"mavlink.{key}", "must be a UDP port 1..65535"))
    link = config.link
    for key in ("drop_probability", "duplicate_probability", "reorder_probability"):
        rules.append((0.0 <= getattr(link, key) <= 1.0, f"link.{key}", "must be a probability in [0, 1]"))
    for key in ("delay_s", "delay_jitter_s", "reorder_delay_s"):
        rules.append((0.0 <= getattr(link, key) <= 10.0, f"link.{key}", "must be in [0, 10] s"))
    rules.append((link.directions in ("in", "out", "both"), "link.directions", "expected 'in', 'out' or 'both'"))
    for f in dataclasses.fields(ImuNoise):
        value = getattr(config.imu, f.name)
        if isinstance(value, float):                 # noise and random-walk levels; biases may be negative
            rules.append((value >= 0, f"imu.{f.name}", "must be >= 0"))
    _raise_first(rules, src)


def _raise_first(rules: list[tuple[bool, str, str]], src: str) -> None:
    for ok, key, problem in rules:
        if not ok:
            raise ConfigError(f"{src}: {key}: {problem}")
