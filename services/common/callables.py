"""What an optional interface extension looks like from the outside: does a callable take a keyword."""

from __future__ import annotations

import inspect
from collections.abc import Callable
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
