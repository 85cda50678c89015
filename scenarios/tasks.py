"""The runner's concurrent waits, structured: every task lives inside a `TaskGroup` and none outlives its wait.

`race(*awaitables)`: run them together; the first to finish wins, the group then cancels the others and waits
for them to end (a cancelled flight closes its connection on its way out). An exception in any of them is raised
as it is (the first, if several), never left behind in a forgotten task.
"""
from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import Any


class _Won(Exception):
    """Raised by the first awaitable to finish: ends the group, which cancels the rest."""


async def race(*awaitables: Awaitable[Any]) -> tuple[int, Any]:
    """(index, result) of the first of `awaitables` to finish; the others are cancelled and awaited."""
    won: list[tuple[int, Any]] = []

    async def run(i: int, awaitable: Awaitable[Any]) -> None:
        result = await awaitable
        won.append((i, result))
        raise _Won

    try:
        async with asyncio.TaskGroup() as tg:
            for i, awaitable in enumerate(awaitables):
                tg.create_task(run(i, awaitable))
    except* _Won:
        pass
    except* Exception as group:
        raise group.exceptions[0] from None
    return won[0]
