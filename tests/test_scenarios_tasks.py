"""scenarios.tasks.race: the first awaitable wins, the others are cancelled and awaited (none outlives the race),
an exception comes out as it is."""
from __future__ import annotations

import asyncio

import pytest

from scenarios.tasks import race


def test_the_first_to_finish_wins_and_the_others_end_with_the_race():
    ended = []

    async def slow():
        try:
            await asyncio.sleep(60)
        finally:
            ended.append("slow")          # its cleanup ran before race returned

    async def main():
        result = await race(slow(), asyncio.sleep(0.01, result="fast"))
        return result, list(ended), [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]

    (index, value), ended_at_return, left = asyncio.run(main())
    assert (index, value) == (1, "fast") and ended_at_return == ["slow"] and left == []


def test_an_exception_in_a_racer_is_raised_as_itself():
    async def fails():
        raise ValueError("bad scenario")

    with pytest.raises(ValueError, match="bad scenario"):
        asyncio.run(race(fails(), asyncio.sleep(60)))
