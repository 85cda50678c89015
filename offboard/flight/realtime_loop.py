"""The real-time control loop (the app without --lockstep): one step per slot of the fixed-rate schedule
(`offboard.flight.ticker`: slot k at t0 + k / rate on the monotonic clock, never re-based on a late wake-up), with its
deadline accounting. A wake-up after more than one slot has expired steps once and counts the slots it skipped;
each wake-up's lateness and each step's compute time go to `LoopStats`, and `DeadlineWatch` warns once when a
window misses too many slots (offboard.flight.core.supervisor)."""
from __future__ import annotations

import time
from collections.abc import Callable

from offboard.flight.core.control_step import LoopStats
from offboard.flight.core.supervisor import DeadlineWatch, Finding
from offboard.flight.ticker import Ticker


async def fixed_rate_loop(rate_hz: float, step: Callable[[float], None], stats: LoopStats,
                          act: Callable[[Finding | None], None], clock: Callable[[], float] = time.monotonic) -> None:
    """`step(t)` at t [s] since the loop started, `rate_hz` times a second until cancelled; the deadline watch's
    findings go to `act`. `clock` is the ticker's (CLOCK_MONOTONIC)."""
    ticker = Ticker(1.0 / rate_hz)
    deadlines = DeadlineWatch(1.0 / rate_hz)
    try:
        while True:
            expired = await ticker.wait()
            now = clock()
            stats.deadline_misses += expired - 1
            act(deadlines.observe(now - ticker.t0, expired - 1))
            stats.lateness_s.append(now - ticker.slot_time(ticker.k))
            step(now - ticker.t0)
            stats.compute_s.append(clock() - now)
    finally:
        ticker.close()
