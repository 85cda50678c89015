"""The fixed-rate schedule of the offboard app's control loop (offboard.flight.ticker) and the real-time loop on it
(offboard.flight.realtime_loop)."""
from __future__ import annotations

import asyncio
import time

import pytest

from offboard.flight.core.control_step import LoopStats
from offboard.flight.realtime_loop import fixed_rate_loop
from offboard.flight.ticker import Ticker

PERIOD_S = 0.004


def run(coro):
    return asyncio.run(coro)


@pytest.mark.parametrize("timerfd", [True, False])
@pytest.mark.timing
def test_slots_follow_the_schedule_and_a_stall_counts_the_missed_ones(timerfd):
    async def main():
        ticker = Ticker(PERIOD_S)
        if not timerfd:
            ticker.close()                        # the asyncio.sleep fallback
        try:
            counts = [await ticker.wait() for _ in range(5)]
            now = time.monotonic()
            assert now >= ticker.slot_time(ticker.k), "never before its slot"
            time.sleep(3.5 * PERIOD_S)            # the loop is blocked for three and a half periods
            stalled = await ticker.wait()
            return counts, stalled, ticker.k
        finally:
            ticker.close()
    counts, stalled, k = run(main())
    assert all(c >= 1 for c in counts) and sum(counts) + stalled == k
    assert stalled >= 3, "the slots that expired during the stall are reported, not silently dropped"


def test_the_schedule_does_not_drift():
    async def main():
        ticker = Ticker(PERIOD_S)
        try:
            while ticker.k < 50:
                await ticker.wait()
            return ticker.t0, ticker.k, time.monotonic()
        finally:
            ticker.close()
    t0, k, now = run(main())
    assert now >= t0 + k * PERIOD_S and k >= 50


@pytest.mark.timing
def test_the_real_time_loop_steps_once_per_wake_up_and_counts_the_slots_it_skipped():
    stats, times, found = LoopStats(), [], []

    async def main():
        ten = asyncio.Event()

        def step(t: float) -> None:
            times.append(t)
            if len(times) == 3:
                time.sleep(3.5 * PERIOD_S)        # one step blocks the loop for three and a half periods
            if len(times) == 10:
                ten.set()
        loop = asyncio.create_task(fixed_rate_loop(1.0 / PERIOD_S, step, stats, found.append))
        await ten.wait()
        loop.cancel()                             # as the app does at the end of the flight
        with pytest.raises(asyncio.CancelledError):
            await loop
    run(main())
    assert len(times) == 10 and times == sorted(times) and times[0] > 0.0
    assert stats.deadline_misses >= 2, "of the 3 or more slots that expired in the stall, all but the one stepped"
    assert len(stats.lateness_s) == len(stats.compute_s) == 10 and min(stats.lateness_s) >= 0.0
    assert max(stats.compute_s) >= 3.5 * PERIOD_S
    assert len(found) == 10                       # the deadline watch is asked at every wake-up
