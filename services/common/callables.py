"""What an optional interface extension looks like from the outside: does a callable take a keyword."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Any


def takes_keyword(fn: Callable[..., Any] | None, name: str) -> bool:
    """True when ``fn`` accepts ``name=`` (a parameter of that name, or ``**kwargs``). Checked once per
    backend by callers, not per call: ``inspect.signature`` is not free. ``None`` (no such method): False."""
    if fn is None:
        return False
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


async def call_model(fn: Callable[..., Any], *args: Any, executor: Executor) -> Any:
    """Await an ``async def`` model method on this loop; run a sync one on ``executor`` (the model's own
    thread: MuJoCo and torch state stay on the thread that made them) and await what it returns if that
    is awaitable."""
    if inspect.iscoroutinefunction(fn):
        return await fn(*args)
    out = await asyncio.get_running_loop().run_in_executor(executor, lambda: fn(*args))
    return await out if inspect.isawaitable(out) else out
