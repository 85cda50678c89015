"""The fixed-rate schedule of the offboard app's control loop (offboard.ticker)."""
from __future__ import annotations

import asyncio
import time

import pytest

from offboard.ticker import Ticker

PERIOD_S = 0.004


def run(coro):
    return asyncio.run(coro)


@pytest.mark.parametrize("timerfd", [True, False])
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
