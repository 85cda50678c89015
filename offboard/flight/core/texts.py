"""The vehicle's STATUSTEXT lines, de-duplicated: the same text is shown and logged at most once per
TEXT_REPEAT_S, because a vehicle answering a flood of bad commands repeats one line thousands of times a second,
which would make the app slower than its input."""
from __future__ import annotations

import math

TEXT_REPEAT_S = 1.0
TEXTS_TRACKED = 256             # distinct texts remembered for that (then forgotten all at once)


class TextFilter:
    """`show(text, now)`: whether a vehicle text arriving at `now` [s] is shown; `repeated` counts the others."""

    def __init__(self) -> None:
        self.repeated = 0
        self._seen: dict[str, float] = {}   # text -> when it was last shown

    def show(self, text: str, now: float) -> bool:
        if now - self._seen.get(text, -math.inf) < TEXT_REPEAT_S:
            self.repeated += 1
            return False
        if len(self._seen) >= TEXTS_TRACKED:
            self._seen.clear()
        self._seen[text] = now
        return True
