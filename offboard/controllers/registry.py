"""The controller registry: every law any harness flies, by name (docs/controllers.md).

A name is one of
- a shipped controller (SHIPPED: amrise, mrise, px4, se3, se3i, indi),
- an installed package's entry point in the group ENTRY_POINT_GROUP ("mrise_offboard.controllers"), by its name,
- `MODULE:NAME`: the attribute NAME of the module MODULE (a dotted module on sys.path, or a path to a .py file).

Each resolves to a factory with the builders' signature `factory(nominal, gains, **overrides) -> Controller`
(`gains` a gain file path or shipped name, or None for the controller's own). `make_controller` builds it and,
for anything but the shipped laws on private kernels (so INDI too), checks it before anything flies
(`check_controller`: the interface, then a trial call on two hovering vehicles, shapes, dtypes and finite values);
every problem is a `ControllerError`, one line naming the module and what is wrong. A factory may declare a tuning space (`factory.tuning_space = TuningSpace(...)`)
that `scenarios tune` searches by the same procedure as the shipped ones.
"""
from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offboard.controllers.base import Command, Controller, Estimate, Reference

ENTRY_POINT_GROUP = "mrise_offboard.controllers"


class ControllerError(ValueError):
    """A controller name that resolves to nothing usable (one line, naming the module and what is wrong)."""


UnknownControllerError = ControllerError      # the name callers have caught since the registry was a dict


@dataclass(frozen=True)
class TuningParam:
    """One dimension of a tuning space: a factory override `name` searched in [low, high] (log-uniform if `log`).
    `fraction`: the value is a fraction of the gain's stable interval (the MRISE spaces of scenarios.tune)."""

    name: str
    low: float
    high: float
    log: bool = False
    fraction: bool = False


@dataclass(frozen=True)
class TuningSpace:
    """What `scenarios tune` searches for a controller, and how it writes the tuned gain file: the table `table`
    holding every field of the controller's `gains` (a flat dataclass), which the factory reads back."""

    params: tuple[TuningParam, ...]
    table: str


def _mrise(name: str) -> Callable:
    def factory(nominal, gains=None, **overrides):
        from offboard.controllers.amrise import AdaptiveMrise, Mrise
        from offboard.controllers.gains import load_gains
        g = load_gains(name if gains is None else gains)
        if overrides:
            g = g.with_overrides(**overrides)
        return (AdaptiveMrise if name == "amrise" else Mrise)(nominal, g)
    return factory


def _px4(nominal, gains=None, **overrides):
    from offboard.controllers.px4_cascade import make_px4_cascade
    return make_px4_cascade(nominal, "px4" if gains is None else gains, **overrides)


def _se3(name: str) -> Callable:
    def factory(nominal, gains=None, **overrides):
        import dataclasses

        from offboard.controllers.se3 import Se3, Se3Gains, Se3I, Se3IGains
        cls, gain_cls = (Se3, Se3Gains) if name == "se3" else (Se3I, Se3IGains)
        g = gain_cls.load(name if gains is None else gains)
        if overrides:
            g = gain_cls.from_dict({"se3": {**dataclasses.asdict(g), **overrides}}, "<override>")
        return cls(nominal, g)
    return factory


@dataclass(frozen=True)
class Shipped:
    factory: Callable | str    # the builders' signature, imports its module only when called; or "module:attr"
    description: str
    label: str                 # its row label in tables
    plugin: bool = False       # built on the public interface only: resolved and checked as a plugin is


SHIPPED: dict[str, Shipped] = {
    "amrise": Shipped(_mrise("amrise"), "adaptive modified RISE (the paper's law), gains "
                      "offboard/controllers/gains/amrise.toml", "adaptive MRISE"),
    "mrise": Shipped(_mrise("mrise"), "non-adaptive MRISE baseline (lambda frozen), gains "
                     "offboard/controllers/gains/mrise.toml", "MRISE"),
    "px4": Shipped(_px4, "PX4-like position/attitude/rate cascade, gains offboard/controllers/gains/px4.toml",
                   "PX4 cascade"),
    "se3": Shipped(_se3("se3"), "geometric SE(3) tracking control (Lee et al. 2010), gains "
                   "offboard/controllers/gains/se3.toml", "SE(3)"),
    "se3i": Shipped(_se3("se3i"), "geometric SE(3) with integral action (geometric PID), gains "
                    "offboard/controllers/gains/se3i.toml", "SE(3)+I"),
    "indi": Shipped("offboard.controllers.indi:make_indi", "INDI (Smeur et al. 2016 inner loop, Tal and Karaman 2021 position loop), built on the "
                    "public interface only, gains offboard/controllers/gains/indi.toml", "INDI", plugin=True),
}
CONTROLLERS: dict[str, str] = {name: s.description for name, s in SHIPPED.items()}
LABELS: dict[str, str] = {name: s.label for name, s in SHIPPED.items()}
CONTROLLER_HELP = (f"{', '.join(SHIPPED)}, an installed entry point of {ENTRY_POINT_GROUP!r} by name, or MODULE:NAME "
                   "(a factory in a dotted module or a .py file; docs/controllers.md); default amrise")


@dataclass(frozen=True)
class ControllerInfo:
    name: str                  # as given
    factory: Callable
    origin: str                # "shipped", "entry point NAME = VALUE (DIST)", "module MODULE"
    trusted: bool              # a shipped law built on private kernels: not trial-called

    @property
    def label(self) -> str:
        return LABELS.get(self.name) or self.name

    @property
    def tuning(self) -> TuningSpace | None:
        space = getattr(self.factory, "tuning_space", None)
        if space is not None and not isinstance(space, TuningSpace):
            raise ControllerError(f"controller {self.name!r} ({self.origin}): tuning_space: "
                                  f"expected a registry.TuningSpace, "
                                  f"got {type(space).__name__}")
        return space

    @property
    def stem(self) -> str:
        """The name as a file stem (tuned gain files): `pkg.mod:make` -> `pkg.mod-make`."""
        return "".join(c if c.isalnum() or c in "._-" else "-" for c in self.name)


def entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    """The installed factories of ENTRY_POINT_GROUP by name."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def known_names() -> list[str]:
    return [*SHIPPED, *(n for n in entry_points() if n not in SHIPPED)]


@functools.lru_cache(maxsize=64)
def controller_info(name: str) -> ControllerInfo:
    """Resolve `name` (module docstring); ControllerError if nothing usable answers to it."""
    if not isinstance(name, str) or not name:
        raise ControllerError(f"controller: expected a name or MODULE:NAME, got {name!r}")
    if name in SHIPPED:
        factory = SHIPPED[name].factory
        if isinstance(factory, str):
            module, _, attr = factory.partition(":")
            factory = getattr(importlib.import_module(module), attr)
        return ControllerInfo(name, factory, "shipped", not SHIPPED[name].plugin)
    eps = entry_points()
    if name in eps:
        ep = eps[name]
        dist = f" ({ep.dist.name} {ep.dist.version})" if ep.dist is not None else ""
        origin = f"entry point {ep.name} = {ep.value}{dist}"
        try:
            factory = ep.load()
        except Exception as exc:                              # noqa: BLE001 (any import error is the plugin's)
            raise ControllerError(f"controller {name!r}: {origin}: cannot load: {type(exc).__name__}: {exc}") from None
        return ControllerInfo(name, _callable(factory, f"controller {name!r} ({origin})"), origin, False)
    module, sep, attr = name.rpartition(":")
    if not sep or not module or not attr:
        raise ControllerError(f"controller: unknown {name!r} (known: {', '.join(known_names())}; or MODULE:NAME)")
    mod = _import(module, f"controller {name!r}")
    if not hasattr(mod, attr):
        raise ControllerError(f"controller {name!r}: module {module} has no {attr!r}")
    return ControllerInfo(name, _callable(getattr(mod, attr), f"controller {name!r}: module {module}, {attr}"),
                          f"module {module}", False)


def _import(module: str, who: str):
    try:
        if module.endswith(".py") or "/" in module:
            path = Path(module)
            if not path.is_file():
                raise ControllerError(f"{who}: module file {module}: not found")
            key = f"_mrise_plugin_{abs(hash(str(path.resolve())))}"
            if key in sys.modules:
                return sys.modules[key]
            spec = importlib.util.spec_from_file_location(key, path)
            mod = importlib.util.module_from_spec(spec)
            sys.modules[key] = mod
            try:
                spec.loader.exec_module(mod)
            except BaseException:
                del sys.modules[key]
                raise
            return mod
        return importlib.import_module(module)
    except ControllerError:
        raise
    except Exception as exc:                                  # noqa: BLE001 (whatever the plugin's import raises)
        raise ControllerError(f"{who}: module {module} does not import: {type(exc).__name__}: {exc}") from None


def _callable(obj: object, origin: str) -> Callable:
    if not callable(obj):
        raise ControllerError(f"{origin}: not callable (a factory `NAME(nominal, gains, **overrides) -> "
                              f"Controller`), got {type(obj).__name__}")
    return obj


def make_controller(name: str, nominal, gains: str | Path | None = None, **overrides: object) -> Controller:
    """The controller `name` (module docstring) built with the nominal parameters, a gain file (path or shipped
    name; default: the controller's own) and gain overrides by field name (amrise/mrise: `alpha2=30`; px4:
    `rate__mc_rollrate_p=0.2`; se3: `kx_per_kg=12`). Bad names or values raise a one-line ValueError subclass
    (`ControllerError`, `GainsError`, ...); a controller from outside the project is checked by a trial call."""
    info = controller_info(name)
    if info.trusted:
        return info.factory(nominal, gains, **overrides)
    try:
        ctrl = info.factory(nominal, gains, **overrides)
    except ValueError as exc:              # the plugin's own one-line gain errors (GainsError is one)
        raise ControllerError(f"controller {name!r} ({info.origin}): {exc}") from None
    except Exception as exc:                                  # noqa: BLE001
        raise ControllerError(f"controller {name!r} ({info.origin}): the factory raised "
                              f"{type(exc).__name__}: {exc}") from None
    return check_controller(ctrl, nominal, f"controller {name!r} ({info.origin})")


REQUIRED = ("reset", "update", "signals")
OPTIONAL = ("set_ground_hold", "set_torque_applied", "lambda_hat", "signal_layout", "signal_row", "loop_kernel",
            "set_time")
_FIELDS = (("thrust_n", (), np.floating), ("torque_flu_nm", (3,), np.floating),
           ("motor_speed_cmd_rad_s", (4,), np.floating), ("saturated", (), np.bool_),
           ("q_sp_enu_flu", (4,), np.floating), ("rates_sp_flu", (3,), np.floating))


def check_controller(ctrl: object, nominal, where: str) -> Controller:
    """`ctrl` if it satisfies the interface (docs/controllers.md), adapted if it lacks only optional methods;
    ControllerError naming `where` and the problem otherwise. The trial call: reset for two vehicles hovering at
    1 m, two updates 2 ms apart; each Command field an ndarray of its shape and dtype, every value finite."""
    missing = [m for m in REQUIRED if not callable(getattr(ctrl, m, None))]
    if missing:
        raise ControllerError(f"{where}: the object ({type(ctrl).__name__}) has no {', '.join(missing)}(): not a "
                              "Controller (docs/controllers.md)")
    if not isinstance(getattr(ctrl, "name", None), str):
        raise ControllerError(f"{where}: the object ({type(ctrl).__name__}) has no `name` string")
    if Controller not in type(ctrl).__mro__:      # inherits the protocol, so has its defaults
        ctrl = _Adapted(ctrl)
    n = 2
    est = Estimate(p_enu=np.array([[0.0, 0.0, 1.0]] * n), v_enu=np.zeros((n, 3)), a_enu=np.zeros((n, 3)),
                   q_enu_flu=np.array([[1.0, 0.0, 0.0, 0.0]] * n), omega_flu=np.zeros((n, 3)),
                   omega_dot_flu=np.zeros((n, 3)))
    ref = Reference(p_enu=np.array([0.0, 0.0, 1.0]), v_enu=np.zeros(3), a_enu=np.zeros(3), jerk_enu=np.zeros(3),
                    snap_enu=np.zeros(3), yaw=0.0, yaw_rate=0.0, yaw_acc=0.0)
    try:
        ctrl.reset(n, 0.0, est, ref)
        ctrl.set_ground_hold(np.zeros(n, dtype=bool))
        cmds = [ctrl.update(t, est, ref) for t in (0.0, 0.002)]
        ctrl.signals()
    except Exception as exc:                                  # noqa: BLE001
        raise ControllerError(f"{where}: the trial call raised {type(exc).__name__}: {exc}") from None
    for cmd in cmds:
        if not isinstance(cmd, Command):
            raise ControllerError(f"{where}: update() returned {type(cmd).__name__}, expected "
                                  "offboard.controllers.base.Command")
        for field, shape, kind in _FIELDS:
            value = getattr(cmd, field)
            want = (n, *shape)
            if not isinstance(value, np.ndarray) or value.shape != want or not np.issubdtype(value.dtype, kind):
                got = (f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__)
                raise ControllerError(f"{where}: update() for {n} vehicles: Command.{field}: expected "
                                      f"{'bool' if kind is np.bool_ else 'float'} {want}, got {got}")
            if kind is not np.bool_ and not np.all(np.isfinite(value)):
                raise ControllerError(f"{where}: update() at hover: Command.{field} is not finite: {value.tolist()}")
    return ctrl


class _Adapted(Controller):
    """A controller object that does not inherit `Controller`: its own methods, the protocol's defaults for the
    optional ones it lacks (docs/controllers.md, "What you get for free"); other attributes read through."""

    def __init__(self, inner: object) -> None:
        self._inner = inner
        self.name = inner.name
        for m in (*REQUIRED, *OPTIONAL):
            if callable(getattr(inner, m, None)):
                setattr(self, m, getattr(inner, m))

    def __getattr__(self, attr: str):
        return getattr(self.__dict__["_inner"], attr)

