"""Files the runs write: atomically (a run stopped half-way leaves complete files or none, never a truncated one),
JSON with non-finite numbers as null, the plant's TOML configuration, and the versions block of every result.
"""
from __future__ import annotations

import json
import math
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np

from mavlink_bridge.files import write_replacing

REPO_DIR = Path(__file__).resolve().parent.parent


def write_atomic(path: Path, content: str | bytes, what: str = "") -> None:
    """Write `content` to `path` through a temporary file in the same folder and a rename that replaces only an
    absent or regular file (`mavlink_bridge.files.write_replacing`: a device node, a directory or a symbolic link
    at `path` is refused with OutputFileError, issue 28)."""
    write_replacing(path, content, what)


def _jsonable(value):
    """numpy scalars and arrays, tuples, Paths and non-finite floats (as null) for json.dumps."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: Path, data: dict) -> None:
    write_atomic(path, json.dumps(_jsonable(data), indent=1, allow_nan=False) + "\n")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """HEAD of the project's repository, with "-dirty" when the work tree has changes (read only)."""
    try:
        head = subprocess.run(["git", "-C", str(REPO_DIR), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(REPO_DIR), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.TimeoutExpired):
        return None


def versions() -> dict[str, str | None]:
    """What produced a result: interpreter, the numeric and MAVLink stacks, the recorder, the project commit."""
    return {"python": platform.python_version(), "numpy": _version("numpy"), "numba": _version("numba"),
            "pymavlink": _version("pymavlink"), "rerun": _version("rerun-sdk"), "project": _version("mrise-offboard"),
            "git_commit": git_commit(), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}


# --- TOML out (the plant's --config) -----------------------------------------------------------------------------
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        x = float(value)
        return repr(x) if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(value, str):
        return json.dumps(value)          # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"toml: cannot write {type(value).__name__}")


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else json.dumps(key)


def dumps_toml(data: dict, header: str = "") -> str:
    """A TOML document of `data`: scalars at the top, then one [table] per dict value (nested dicts inline)."""
    lines = [f"# {line}" for line in header.splitlines()]
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if k not in tables]
    for name, table in tables.items():
        lines += ["", f"[{_toml_key(name)}]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"
