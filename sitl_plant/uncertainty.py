"""Parametric uncertainty: the plant's TRUE parameters are nominal x (1 + delta) per parameter.

Parameter names are the keys of `params.UNCERTAIN_FIELDS` (mass, inertia, thrust_coeff, yaw_drag_coeff,
arm_length, rotor_inertia, drag, motor_k_tau); "drag" scales both K_d and K_a, "inertia" all three axes. The
controller is built with the nominal set only. Deltas are fixed (`apply_uncertainty`) or sampled from a seeded
distribution (`sample_uncertainty`):
- "uniform": delta ~ U[-level, level];
- "truncnormal": delta ~ N(0, (level / 2)^2) truncated to [-level, level] (i.e. at 2 sigma).
Every parameter's column is drawn whatever its level (level 0 gives delta 0), so the deltas of one parameter do
not change when another parameter's level changes, for the same seed.
"""
from __future__ import annotations

import math

import numpy as np

from sitl_plant.vehicle.params import UNCERTAIN_FIELDS, ParamsError, VehicleParams

UNCERTAIN_NAMES: tuple[str, ...] = tuple(UNCERTAIN_FIELDS)
DISTRIBUTIONS = ("uniform", "truncnormal")


def _check_delta(name: str, delta: object, where: str) -> float:
    if name not in UNCERTAIN_FIELDS:
        raise ParamsError(f"{where}: {name}: unknown parameter (known: {', '.join(UNCERTAIN_NAMES)})")
    if isinstance(delta, bool) or not isinstance(delta, (int, float, np.integer, np.floating)):
        raise ParamsError(f"{where}: {name}: expected a number, got {delta!r}")
    d = float(delta)
    if not math.isfinite(d) or d <= -1.0:
        raise ParamsError(f"{where}: {name}: must be a finite fraction > -1, got {delta!r}")
    return d


def apply_uncertainty(nominal: VehicleParams, deltas: dict[str, float]) -> VehicleParams:
    """True parameters nominal x (1 + delta) for the given {name: delta} (fractions, 0.1 = +10 %)."""
    checked = {name: _check_delta(name, d, "uncertainty") for name, d in deltas.items()}
    return nominal.scaled(**checked)


def _levels(level: float | dict[str, float]) -> np.ndarray:
    """Per-parameter levels in UNCERTAIN_NAMES order, each a fraction in [0, 1)."""
    if isinstance(level, dict):
        for name in level:
            if name not in UNCERTAIN_FIELDS:
                raise ParamsError(f"uncertainty level: {name}: unknown parameter "
                                  f"(known: {', '.join(UNCERTAIN_NAMES)})")
        items = [(name, level.get(name, 0.0)) for name in UNCERTAIN_NAMES]
    else:
        items = [("level", level)]
    for name, value in items:
        ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
        if not ok or not 0.0 <= float(value) < 1.0:
            raise ParamsError(f"uncertainty level: {name}: expected a fraction in [0, 1), got {value!r}")
    values = np.array([float(v) for _, v in items])
    return values if isinstance(level, dict) else np.repeat(values, len(UNCERTAIN_NAMES))


def _unit_draws(rng: np.random.Generator, shape: tuple[int, int], distribution: str) -> np.ndarray:
    """Draws in [-1, 1]: uniform, or a standard normal / 2 truncated at +-2 sigma (resampled until inside)."""
    if distribution == "uniform":
        return rng.uniform(-1.0, 1.0, shape)
    z = rng.standard_normal(shape)
    outside = np.abs(z) > 2.0
    while outside.any():
        z[outside] = rng.standard_normal(int(outside.sum()))
        outside = np.abs(z) > 2.0
    return z / 2.0


def sample_uncertainty(nominal: VehicleParams, level: float | dict[str, float], n: int, seed: int,
                       distribution: str = "uniform") -> tuple[list[VehicleParams], np.ndarray]:
    """n true parameter sets around `nominal` and their deltas (n, len(UNCERTAIN_NAMES)), columns in
    UNCERTAIN_NAMES order. `level` is one fraction for every parameter or {name: fraction} (others 0).
    Reproducible: the same (level, n, seed, distribution) gives the same samples."""
    if distribution not in DISTRIBUTIONS:
        raise ParamsError(f"uncertainty: distribution: expected one of {', '.join(DISTRIBUTIONS)}, "
                          f"got {distribution!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ParamsError(f"uncertainty: n: expected a positive integer, got {n!r}")
    levels = _levels(level)
    rng = np.random.default_rng(seed)
    deltas = _unit_draws(rng, (int(n), len(UNCERTAIN_NAMES)), distribution) * levels
    samples = [nominal.scaled(**dict(zip(UNCERTAIN_NAMES, row.tolist()))) for row in deltas]
    return samples, deltas
