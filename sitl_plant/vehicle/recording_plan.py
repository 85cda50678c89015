"""The names of one flight's recording, fixed before rerun is imported (`.recording` imports it: 0.5 s).

A MAVLink flight is one recording in two parts with one recording id, merged when the flight ends: the app's
`<log>.app.rrd` (`offboard.logs.recorder.FlightRecorder`) and the plant's `<log>.plant.rrd`, which the plant writes
when started with `plant_args()` (`sitl-plant --log ... --recording-id ...`). Everything here is plain Python, so
`offboard demo` can start the plant with its part named before the app has imported rerun, and `sitl-plant` can
refuse a bad `--log` in one line without importing it either.
"""
from __future__ import annotations

import math
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

from mavlink_bridge.files import OutputFileError, check_output

# Disk use of a recording [bytes per second of simulated flight], measured on a 25 s lockstep hover at 250 Hz
# (December 2026): the app's part 0.40 MB/s, the plant's 0.14 MB/s, and the merged file their sum, written while
# both parts still exist. `--log-rate` scales the rows, and so roughly the size.
BYTES_PER_S = 2 * 0.55e6
FULL_RATE_HZ = 250.0
# The landing that follows the flight, whose length depends on the height: from the lifted helix' top (32 m) PX4's
# descent speeds need about 27 s.
LANDING_ALLOWANCE_S = 30.0


class RecordingError(ValueError):
    """A recording cannot be opened or finished; the message is one line naming the option and the problem."""


def check_log_path(path: str | os.PathLike, suffix: str = ".rrd", option: str = "--log") -> Path:
    """`path` as a Path if a recording can be written there: an .rrd name (or `suffix`: .ulg for --ulog) in a
    writable directory."""
    p = Path(path)
    if p.suffix != suffix:
        raise RecordingError(f"{option} {path}: expected a file name ending in {suffix}")
    return writable_file(p, option)


def writable_file(path: str | Path, option: str, error: type[Exception] = RecordingError) -> Path:
    """An output file named by `option`: a regular file or none yet, in an existing, writable directory (`error`
    with one line otherwise: a directory or a FIFO would fail later with a traceback, or block; a device node or a
    symbolic link would be replaced by the final rename, issue 28). `mavlink_bridge.files.check_output`'s rule."""
    try:
        return check_output(path, option)
    except OutputFileError as exc:
        raise error(str(exc)) from None


def staging_path(path: str | Path) -> Path:
    """Where an output file is written while its command runs, to be renamed over `path` at the end: beside it
    (the same file system, so the rename is atomic), hidden, named by the process, with `path`'s suffix (so an .rrd
    stays one for rerun). An existing file is then replaced whole or not at all."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.tmp{p.suffix}")


def check_recording_id(recording_id: str) -> str:
    if not (isinstance(recording_id, str) and recording_id):
        raise RecordingError(f"--recording-id: expected a non-empty string, got {recording_id!r}")
    return recording_id


def check_rate(rate_hz: float | None) -> float | None:
    """--log-rate: None (every step) or a positive number of rows per simulated second."""
    if rate_hz is not None and not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise RecordingError(f"--log-rate: must be a positive number of Hz, got {rate_hz!r}")
    return rate_hz


@dataclass(frozen=True)
class RecordingPlan:
    """One flight's recording: where it goes, its id, its rate, and the plant flags that make the plant's part."""

    log_path: Path | None            # the merged file (--log); None: a live viewer only
    recording_id: str
    rate_hz: float | None = None     # rows per simulated second on both sides (--log-rate); None: every step
    connect_url: str | None = None   # the live viewer both processes stream to (--spawn)

    @classmethod
    def make(cls, log_path: str | os.PathLike | None, *, recording_id: str | None = None,
             rate_hz: float | None = None, connect_url: str | None = None) -> "RecordingPlan":
        """Checked (RecordingError); a new random recording id unless one is given."""
        return cls(None if log_path is None else check_log_path(log_path),
                   uuid.uuid4().hex if recording_id is None else check_recording_id(recording_id),
                   check_rate(rate_hz), connect_url)

    def check_space(self, flight_s: float) -> None:
        """RecordingError if the file system of --log has less room than a flight of `flight_s` seconds (before its
        landing) will record: a disk that fills up mid-flight loses the recording, and rerun may hang on a file
        it cannot start."""
        if self.log_path is None:
            return
        scale = 1.0 if self.rate_hz is None else min(1.0, self.rate_hz / FULL_RATE_HZ)
        need = BYTES_PER_S * scale * (flight_s + LANDING_ALLOWANCE_S)
        folder = self.log_path.resolve().parent
        free = shutil.disk_usage(folder).free
        if free < need:
            raise RecordingError(f"--log {self.log_path}: {free / 1e6:.1f} MB free in {folder}, the recording of "
                                 f"this flight needs about {need / 1e6:.0f} MB (lower it with --log-rate)")

    def part(self, side: str) -> Path | None:
        """The file of one side's part ("app" or "plant"), next to the merged file."""
        return None if self.log_path is None else self.log_path.with_suffix(f".{side}.rrd")

    def plant_args(self) -> list[str]:
        """The `sitl-plant` arguments that make the plant write (or stream) its part of this recording."""
        args = ["--recording-id", self.recording_id]
        if self.log_path is not None:
            args += ["--log", str(self.part("plant"))]
        if self.connect_url is not None:
            args += ["--connect", self.connect_url]
        if self.rate_hz is not None:
            args += ["--log-rate", f"{self.rate_hz:g}"]
        return args
