"""Checking a --ulog file name before any socket opens, without importing rerun."""
from __future__ import annotations

import os
from pathlib import Path

from sitl_plant.recording_plan import RecordingError


def check_ulog_path(path: str | os.PathLike) -> Path:
    """`path` as a Path if a ULog can be written there: a .ulg name in a writable directory (RecordingError)."""
    p = Path(path)
    if p.suffix != ".ulg":
        raise RecordingError(f"--ulog {path}: expected a file name ending in .ulg")
    parent = p.resolve().parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise RecordingError(f"--ulog {path}: directory {parent} does not exist or is not writable")
    return p
