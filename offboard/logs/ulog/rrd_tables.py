"""A flight's .rrd read back as tables: per entity path, the sim_time column and the values (rerun's chunk API).

The ULog export reads the merged recording with this, and so do the tests that compare the two.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from sitl_plant.vehicle.recording import SIM_TIMELINE
from sitl_plant.vehicle.recording_plan import RecordingError


@dataclass
class RrdTables:
    """The record batches of one .rrd grouped by entity path (without the leading '/')."""

    path: Path
    batches: dict[str, list[pa.RecordBatch]]
    statics: dict[str, list[pa.RecordBatch]]

    @classmethod
    def read(cls, path: str | os.PathLike) -> "RrdTables":
        path = Path(path)
        try:
            with warnings.catch_warnings():   # a part without footer is read by a full scan, as intended
                warnings.simplefilter("ignore", RerunWarning)
                chunks = RrdReader(path).stream().to_chunks()
        except (RuntimeError, OSError, ValueError) as exc:
            raise RecordingError(f"{path}: not a readable rerun recording: {exc}") from None
        batches: dict[str, list[pa.RecordBatch]] = {}
        statics: dict[str, list[pa.RecordBatch]] = {}
        for chunk in chunks:
            into = statics if chunk.is_static else batches
            into.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk.to_record_batch())
        return cls(path, batches, statics)

    def has(self, entity: str) -> bool:
        return bool(self.batches.get(entity))

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """(sim_time [s] (n,), values (n, k)) of a Scalars entity, in time order (stable)."""
        t, parts = [], []
        for rb in self.batches.get(entity, []):
            if SIM_TIMELINE not in rb.schema.names:
                continue
            t.append(rb.column(SIM_TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9)
            col = rb.column("Scalars:scalars")
            parts.append(np.asarray(col.flatten(), dtype=np.float64).reshape(len(rb), -1))
        if not t:
            return np.empty(0), np.empty((0, 0))
        times, values = np.concatenate(t), np.concatenate(parts)
        order = np.argsort(times, kind="stable")
        return times[order], values[order]

    def texts(self, entity: str) -> list[tuple[float, str, str]]:
        """(sim_time [s], level, text) of a TextLog entity, in time order."""
        out = []
        for rb in self.batches.get(entity, []):
            t = rb.column(SIM_TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in rb.schema.names else None
            for i, text in enumerate(rb.column("TextLog:text").to_pylist()):
                level = levels[i][0] if levels and levels[i] else "INFO"
                out.append((float(t[i]), level, text[0]))
        return sorted(out, key=lambda item: item[0])

    def timed_documents(self, entity: str) -> list[tuple[float, str]]:
        """(sim_time [s], text) of a TextDocument logged on the timeline, in time order."""
        out = []
        for rb in self.batches.get(entity, []):
            if SIM_TIMELINE not in rb.schema.names or "TextDocument:text" not in rb.schema.names:
                continue
            t = rb.column(SIM_TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
            out += [(float(t[i]), text[0]) for i, text in enumerate(rb.column("TextDocument:text").to_pylist())]
        return sorted(out, key=lambda item: item[0])

    def document(self, entity: str) -> str | None:
        for rb in self.statics.get(entity, []):
            if "TextDocument:text" in rb.schema.names:
                return rb.column("TextDocument:text").to_pylist()[0][0]
        return None
