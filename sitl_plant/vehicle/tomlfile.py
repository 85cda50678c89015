"""Reading the project's TOML data files (vehicles, gains, configurations, scenarios, waypoints) in one way.

Every loader turns a file into a dict and reports any problem as one line `file: problem` through its own
exception type, so a user never sees a traceback for a bad file: unreadable, not a regular file (a FIFO, a device,
a directory), larger than MAX_TOML_BYTES, not UTF-8, not valid TOML or nested too deeply for the parser.
The bytes are read by mavlink_bridge.files.read_input, the one bounded reader of the project.
A bare name without ".toml" can refer to a data file shipped inside a package
(`shipped=("offboard", "gains", "gain set")`: package, folder, and what one file is called in messages).
`number_in` is the range check of a number the loaders share, raising each loader's own error.
"""
from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from mavlink_bridge.files import InputFileError, read_input

# The largest shipped data file is 2.7 KB (scenarios/paper_helix_10pct.toml); a hand-written waypoint list of 10,000
# points is about 400 KB. 1 MiB bounds what a mistaken path (/dev/zero, a log file) can cost.
MAX_TOML_BYTES = 1 << 20


def shipped_names(package: str, folder: str) -> list[str]:
    """The names (without .toml) of the data files shipped in `package/folder`."""
    return sorted(p.name.removesuffix(".toml") for p in resources.files(package).joinpath(folder).iterdir()
                  if p.name.endswith(".toml"))


def read_toml(path_or_name: str | Path, error: type[Exception],
              shipped: tuple[str, str, str] | None = None) -> tuple[dict, str]:
    """(parsed table, source label for messages) of a TOML file given by path, or by shipped name.

    Raises `error` with one line naming the file and what is wrong.
    """
    path = Path(path_or_name)
    if shipped is not None and path.suffix != ".toml" and path.parent == Path("."):
        package, folder, what = shipped
        resource = resources.files(package).joinpath(folder, f"{path}.toml")
        if not resource.is_file():
            raise error(f"{path}: no such {what} (shipped: {', '.join(shipped_names(package, folder))})")
        raw, source = resource.read_bytes(), f"{path}.toml"
    else:
        source = str(path)
        try:
            raw = read_input(path, MAX_TOML_BYTES)
        except InputFileError as exc:
            raise error(str(exc)) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise error(f"{source}: not valid TOML: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:      # tomllib parses nested arrays and inline tables recursively, without a limit
        raise error(f"{source}: not valid TOML: arrays or inline tables nested too deeply") from None
    bad = _unprintable_key(data)
    if bad is not None:      # every loader quotes keys in its messages: a newline in one would break the one line
        raise error(f"{source}: key {bad!r}: not printable text on one line")
    return data, source


def _unprintable_key(node) -> str | None:
    """The first key of a parsed document (at any depth) with a control character in it, or None. Iterative: a
    document nested as deeply as the parser allows must not overflow the stack here."""
    stack = [node]
    while stack:
        item = stack.pop()
        items = item.items() if isinstance(item, dict) else enumerate(item) if isinstance(item, list) else ()
        for key, value in items:
            if isinstance(key, str) and not key.isprintable():
                return key
            stack.append(value)
    return None


def number_in(value: object, lo: float, hi: float, strict_lo: bool, error: Callable[[str], Exception]) -> float:
    """`value` as a float in [lo, hi] ((lo, hi] with `strict_lo`); else raise `error(problem)`, the loader's own
    one-line error for the key it reads."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise error(f"expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise error(f"expected a finite number, got {value!r}")
    if x < lo or (strict_lo and x == lo) or x > hi:
        raise error(f"must be in {'(' if strict_lo else '['}{lo:g}, {hi:g}], got {value!r}")
    return x
