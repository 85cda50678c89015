"""Link impairments for tests: drop, delay (+ jitter), duplication and reordering of datagrams (pure, seeded).

`Impairer.process(now, datagram)` says when each copy of a datagram is to be delivered: `[]` when dropped, two
entries when duplicated. Reordering delays the chosen datagram by `reorder_delay_s` more, so the ones sent after
it overtake it. The server queues the copies and hands them over when due (wall time); with every probability 0
and no delay, `process` is the identity and the server bypasses the queue altogether.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinkImpairments:
    """Per-datagram impairments of the offboard link, applied in each direction named by `directions`."""

    drop_probability: float = 0.0
    duplicate_probability: float = 0.0
    reorder_probability: float = 0.0
    delay_s: float = 0.0                 # constant one-way delay [s]
    delay_jitter_s: float = 0.0          # uniform extra delay in [0, jitter] [s]
    reorder_delay_s: float = 0.02        # extra delay of a reordered datagram [s]
    directions: str = "both"             # "in" (to the plant), "out" (from it) or "both"

    @property
    def active(self) -> bool:
        return (self.drop_probability > 0 or self.duplicate_probability > 0 or self.reorder_probability > 0
                or self.delay_s > 0 or self.delay_jitter_s > 0)

    def applies(self, direction: str) -> bool:
        return self.active and self.directions in ("both", direction)


class Impairer:
    """Decides the fate of each datagram with its own seeded generator."""

    def __init__(self, impairments: LinkImpairments, seed: int) -> None:
        self.impairments = impairments
        self._rng = np.random.default_rng(seed)
        self.dropped = 0
        self.duplicated = 0
        self.reordered = 0

    def process(self, now: float, datagram: bytes) -> list[tuple[float, bytes]]:
        """[(deliver_at [s], datagram), ...] for a datagram handed over at `now` [s]."""
        imp, rng = self.impairments, self._rng
        if rng.random() < imp.drop_probability:
            self.dropped += 1
            return []
        copies = 1
        if rng.random() < imp.duplicate_probability:
            copies, self.duplicated = 2, self.duplicated + 1
        out = []
        for _ in range(copies):
            at = now + imp.delay_s + rng.random() * imp.delay_jitter_s
            if rng.random() < imp.reorder_probability:
                at += imp.reorder_delay_s
                self.reordered += 1
            out.append((at, datagram))
        return out
