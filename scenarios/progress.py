"""The progress of a batch command: a tqdm bar (count, rate, ETA) when stdout is a terminal, and one line per
finished item always (the only output when stdout is a file or a pipe, so logs stay one line per item).

tqdm rather than rich: one small package with no dependencies of its own, and `tqdm.write` prints a line above
the bar without tearing it.
"""
from __future__ import annotations

import sys
from typing import TextIO


class Progress:
    """`with Progress(n, "flights") as p: p.done("line")` per finished item."""

    def __init__(self, total: int, unit: str, *, prefix: str = "scenarios: ", stream: TextIO | None = None) -> None:
        self.total, self.unit, self.prefix = total, unit, prefix
        self.stream = stream or sys.stdout
        self.count = 0
        self._bar = None

    def __enter__(self) -> "Progress":
        if self.stream.isatty() and self.total > 1:
            from tqdm import tqdm
            self._bar = tqdm(total=self.total, unit=f" {self.unit}", file=self.stream, dynamic_ncols=True,
                             leave=False, smoothing=0.1)
        return self

    def done(self, line: str | None = None) -> None:
        """One item finished; `line` (without the prefix) is printed above the bar or on its own."""
        self.count += 1
        if line is not None:
            text = f"{self.prefix}{line}"
            if self._bar is not None:
                self._bar.write(text, file=self.stream)
            else:
                print(text, file=self.stream, flush=True)
        if self._bar is not None:
            self._bar.update(1)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.close()
