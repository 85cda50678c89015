""".rrd files through the rerun CLI shipped in rerun-sdk: verify, merge the parts of a flight, footers, row counts.

No recording stream here: these read or rewrite finished files (the recorder, the ULog export and import, the
tests and `scenarios` use them).
"""
from __future__ import annotations

import os
import subprocess
import warnings
from pathlib import Path

from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from mavlink_bridge.files import replace_checked
from sitl_plant.vehicle.recording import PLANT_CHANNELS, RecordingError
from sitl_plant.vehicle.recording_plan import staging_path


# --- the rerun CLI (merge, verify) -----------------------------------------------------------------------------
def rerun_binary() -> Path:
    """The rerun CLI binary shipped in rerun-sdk (not the `rerun` wrapper script, whose PID is not the viewer's)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not os.access(path, os.X_OK):
        raise RecordingError(f"rerun CLI: {path} is missing or not executable (reinstall rerun-sdk)")
    return path


def _rerun(*args: str | os.PathLike) -> subprocess.CompletedProcess:
    env = dict(os.environ, RUST_LOG="warn")
    return subprocess.run([str(rerun_binary()), *map(str, args)], capture_output=True, text=True, env=env,
                          timeout=120)


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "no output"


def verify(path: str | os.PathLike, *, footers: bool = True) -> str | None:
    """None if `rerun rrd verify` accepts the file (with its footer, unless footers=False), else its complaint."""
    res = _rerun("rrd", "verify", f"--check-footers={'true' if footers else 'false'}", path)
    return None if res.returncode == 0 else _last_line(res.stdout + res.stderr)


def merge_parts(parts: list[Path], out: Path) -> None:
    """`rerun rrd merge` of the parts into `out` (complete, with footer); partial parts contribute what they hold.
    (`rerun rrd route`, which copies messages without decoding them at a fifth of the CPU, panics in rerun 0.41 on
    an app part of a MAVLink flight while building the footer: "assertion `left == right` failed", route.rs:257.)"""
    staged = staging_path(out)         # merged beside `out`, renamed over it only if it is a regular file (or none)
    try:
        res = _rerun("rrd", "merge", "--continue-on-error", *parts, "-o", staged)
        if res.returncode != 0:
            raise RecordingError(f"--log {out}: rerun rrd merge failed: {_last_line(res.stderr)}")
        try:
            replace_checked(staged, out, "--log")
        except (OSError, ValueError) as exc:
            raise RecordingError(str(exc)) from None
    finally:
        Path(staged).unlink(missing_ok=True)


def has_footer(path: str | os.PathLike) -> bool:
    """Whether the .rrd ends with its footer, i.e. its writer closed it: one read of the manifest (10 ms for a
    30 s flight) where `verify` decodes every message (0.1-0.2 s)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RerunWarning)
            RrdReader(path).store()
    except (RuntimeError, OSError):   # rerun: "Legacy RRD without footer", or a frame cut short
        return False
    return True


def timed_rows(path: str | os.PathLike) -> dict[str, int]:
    """Non-static rows per entity path ("/plant/position": 7500, ...) of an .rrd, from its chunk headers."""
    rows: dict[str, int] = {}
    with warnings.catch_warnings():   # a part without footer (killed writer) is read by a full scan, as intended
        warnings.simplefilter("ignore", RerunWarning)
        chunks = RrdReader(path).stream().to_chunks()
    for chunk in chunks:
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def part_state(path: Path, expected_rows: int) -> str:
    """'complete', 'missing' or 'partial (<why>): n of m rows' for the plant's part of a flight of m steps."""
    if not path.exists():
        return "missing"
    if has_footer(path):
        return "complete"
    problem = verify(path) or "no footer"
    rows = timed_rows(path).get("/" + PLANT_CHANNELS[0].path, 0)
    return f"partial ({problem}): {rows} plant rows for {expected_rows} control steps"
