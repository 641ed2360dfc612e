"""Small task helpers shared by the links."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any


async def until_first_exits(*coros: Coroutine[Any, Any, None], names: tuple[str, ...] = ()) -> None:
    """Run coroutines together until one returns or raises; cancel the others, then re-raise its error.

    Unlike a TaskGroup, the first failure comes out as itself (not an ExceptionGroup), which is what a
    reconnect loop wants to catch: the reader and the writer of one session end that session together.
    """
    tasks = [asyncio.create_task(c, name=names[i] if i < len(names) else None) for i, c in enumerate(coros)]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    for task in done:
        task.result()
