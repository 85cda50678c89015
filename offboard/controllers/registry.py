"""Controller registry: `make_controller(name, nominal, gains, **overrides)` for every control law we fly.

The baselines (PX4 cascade, SE(3)) are imported only when asked for, so importing this package stays cheap.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from offboard.controllers.base import Controller
from sitl_plant.vehicle.params import VehicleParams

CONTROLLERS: dict[str, str] = {
    "amrise": "adaptive modified RISE (the paper's law), gains offboard/controllers/gains/amrise.toml",
    "mrise": "non-adaptive MRISE baseline (lambda frozen), gains offboard/controllers/gains/mrise.toml",
    "px4": "PX4-like position/attitude/rate cascade, gains offboard/controllers/gains/px4.toml",
    "se3": "geometric SE(3) tracking control (Lee et al. 2010), gains offboard/controllers/gains/se3.toml",
    "se3i": "geometric SE(3) with integral action (geometric PID), gains offboard/controllers/gains/se3i.toml",
}


class UnknownControllerError(ValueError):
    """No controller of that name (one line)."""


def make_controller(name: str, nominal: VehicleParams, gains: str | Path | None = None,
                    **overrides: object) -> Controller:
    """The controller `name` built with the nominal parameters, a gain file (path or shipped name; default: the
    controller's own) and gain overrides by field name (amrise/mrise: `alpha2=30`; px4: `rate__mc_rollrate_p=0.2`;
    se3: `kx_per_kg=12`). Bad names or values raise a one-line `ValueError` subclass (`GainsError`, ...)."""
    if name in ("amrise", "mrise"):
        from offboard.controllers.amrise import AdaptiveMrise, Mrise
        from offboard.controllers.gains import load_gains
        g = load_gains(name if gains is None else gains)
        if overrides:
            g = g.with_overrides(**overrides)
        return (AdaptiveMrise if name == "amrise" else Mrise)(nominal, g)
    if name == "px4":
        from offboard.controllers.px4_cascade import make_px4_cascade
        return make_px4_cascade(nominal, "px4" if gains is None else gains, **overrides)
    if name in ("se3", "se3i"):
        from offboard.controllers.se3 import Se3, Se3Gains, Se3I, Se3IGains
        cls, gain_cls = (Se3, Se3Gains) if name == "se3" else (Se3I, Se3IGains)
        g = gain_cls.load(name if gains is None else gains)
        if overrides:
            g = gain_cls.from_dict({"se3": {**dataclasses.asdict(g), **overrides}}, "<override>")
        return cls(nominal, g)
    raise UnknownControllerError(f"controller: unknown {name!r} (known: {', '.join(CONTROLLERS)})")
