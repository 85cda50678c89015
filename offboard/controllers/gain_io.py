"""Gain files of the baseline controllers (PX4 cascade, SE(3)): TOML tables of numbers -> frozen dataclasses.

Every field of such a dataclass is a float with a default, so a key left out keeps its default (for the PX4
cascade, PX4's own default, as a PX4 parameter that was never set). Problems raise `offboard.controllers.gains.GainsError`
with one line `file: section.key: problem`.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from offboard.controllers.gains import SHIPPED_GAINS, GainsError
from sitl_plant.vehicle.tomlfile import read_toml


def read_gain_file(path_or_name: str | Path) -> tuple[dict, str]:
    """The parsed TOML of a gain file given by path, or by shipped name ("px4", "se3"), and its source label."""
    return read_toml(path_or_name, GainsError, shipped=SHIPPED_GAINS)


def numbers_from_table(cls, table: object, source: str, section: str = ""):
    """An instance of the float-only frozen dataclass `cls` from a TOML table; each value finite and >= 0."""
    where = f"{section}." if section else ""
    if not isinstance(table, dict):
        raise GainsError(f"{source}: {section or '<top>'}: expected a table, got {table!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    values = {}
    for key, raw in table.items():
        if key not in names:
            raise GainsError(f"{source}: {where}{key}: unknown key (known: {', '.join(names)})")
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise GainsError(f"{source}: {where}{key}: expected a number, got {raw!r}")
        if not math.isfinite(raw) or raw < 0:
            raise GainsError(f"{source}: {where}{key}: must be a finite number >= 0, got {raw!r}")
        values[key] = float(raw)
    return cls(**values)


def check_sections(data: dict, source: str, sections: tuple[str, ...]) -> None:
    """Only the known top-level tables may appear."""
    for key in data:
        if key not in sections:
            raise GainsError(f"{source}: {key}: unknown table (known: {', '.join(sections)})")
