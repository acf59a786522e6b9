"""The anytime tournament's wait: a step's per-candidate predictions, kept as they arrive until a
cut-off, the late ones cancelled (so a slow world-model replica costs its candidates, not the step).

Pure asyncio (the steering core's purity test covers it).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Sequence
from typing import Any


async def arrivals(
    parts: Sequence[Awaitable[Any]], timeout_s: float, need: int = 0
) -> tuple[dict[int, Any], dict[int, BaseException]]:
    """Await ``parts`` (one per candidate) for at most ``timeout_s`` seconds: ``(results, errors)`` by
    position, what had not answered by then cancelled and in neither. Once so many failed that fewer
    than ``need`` can still arrive (a vote needs two), the wait ends at once: nothing can be voted on."""
    tasks = {asyncio.ensure_future(p): i for i, p in enumerate(parts)}
    results: dict[int, Any] = {}
    errors: dict[int, BaseException] = {}
    loop = asyncio.get_running_loop()
    end = loop.time() + max(0.0, timeout_s)
    pending = set(tasks)
    try:
        while pending:
            left = end - loop.time()
            if left <= 0:
                break
            done, pending = await asyncio.wait(pending, timeout=left, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t.cancelled():  # cancelled by the world model itself: it did not arrive
                    continue
                exc = t.exception()
                if exc is None:
                    results[tasks[t]] = t.result()
                else:
                    errors[tasks[t]] = exc
            if len(results) + len(pending) < need:
                break
    finally:  # the deadline passed, too many failed for a vote, or the step itself was cancelled
        for t in pending:
            t.cancel()
        if pending:
            await asyncio.gather(*pending, return_exceptions=True)
    return results, errors
