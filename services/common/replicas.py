"""Serve replica options from a service's settings section (``num_replicas``, ``num_cpus``, ``num_gpus``):
one rule for the policy, world model and critic deployments. Plain dicts, no ray import."""

from __future__ import annotations

import functools
import time
from collections.abc import Awaitable, Callable
from typing import Any


def replica_options(section: Any, max_ongoing_requests: int, env_vars: dict[str, str] | None = None) -> dict[str, Any]:
    actor: dict[str, Any] = {"num_cpus": section.num_cpus, "num_gpus": section.num_gpus}
    if env_vars:
        actor["runtime_env"] = {"env_vars": dict(env_vars)}
    return {"num_replicas": section.num_replicas, "max_ongoing_requests": int(max_ongoing_requests),
            "ray_actor_options": actor}


def torch_device(section: Any) -> str:
    """A replica given GPUs runs its torch model on CUDA, otherwise on the CPU."""
    return "cuda" if section.num_gpus > 0 else "cpu"


def timed_request(fn: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    """Wrap a deployment's async verb so the replica keeps how long each request spent in it, from entry
    to return (``self._recent_request_ms``, a deque the replica creates): the caller's wait minus this is
    routing and transport; this minus the backend's own compute is the replica's bookkeeping and queueing."""

    @functools.wraps(fn)
    async def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return await fn(self, *args, **kwargs)
        finally:
            self._recent_request_ms.append((time.perf_counter() - t0) * 1e3)

    return wrapper
