"""A world model served by several replicas, some of them slow: how the anytime tournament is measured
on the real task (``bench/anytime_slow.py``).

Each candidate of a step is one request, routed to a replica drawn at random (as Serve's router spreads
the Serve handle's per-candidate requests); a request on a slow replica answers ``delay_s`` late. The
plain ``predict`` (one batched request, what a step without ``anytime`` sends) is as late as its slowest
candidate's replica. The draw is seeded by the step's candidates, so two arms meeting the same step
route it alike. Replica delays are asyncio sleeps: a step that gives up cancels them, and nothing
holds the wrapped model's thread while a request waits.
"""

from __future__ import annotations

import asyncio
import zlib
from collections.abc import Awaitable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.types import Observation


@dataclass(frozen=True)
class SlowReplicas:
    """``replicas`` replicas, the first ``slow`` of them answering ``delay_s`` late."""

    replicas: int = 5
    slow: int = 1
    delay_s: float = 30.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.replicas < 1 or not 0 <= self.slow <= self.replicas or self.delay_s < 0:
            raise ValueError(f"need replicas >= 1, 0 <= slow <= replicas and delay_s >= 0, got {self}")

    def late(self, candidates: np.ndarray) -> np.ndarray:
        """Per candidate: whether its request lands on a slow replica."""
        c = np.ascontiguousarray(candidates)
        rng = np.random.default_rng([self.seed, zlib.crc32(c.tobytes())])
        return rng.integers(0, self.replicas, len(c)) < self.slow


class SlowReplicaWorldModel:
    """``inner`` (a sync ``predict(obs, candidates)`` model, thread-safe) behind :class:`SlowReplicas`;
    an ``IncrementalWorldModel``. Per re-plan (``obs.seq``) it keeps how many of the step's requests went
    to a fast replica and how many were sent (:meth:`take_routes`)."""

    def __init__(self, inner: Any, replicas: SlowReplicas) -> None:
        self.inner, self.replicas = inner, replicas
        self._routes: dict[int, tuple[int, int]] = {}

    def _route(self, obs: Observation, candidates: np.ndarray) -> np.ndarray:
        late = self.replicas.late(candidates)
        self._routes[obs.seq] = (int((~late).sum()), len(late))
        return late

    def take_routes(self) -> dict[int, tuple[int, int]]:
        """``{seq: (fast, sent)}`` since the last call (one episode's), and forget them."""
        out, self._routes = self._routes, {}
        return out

    async def _one(self, obs: Observation, candidate: np.ndarray, late: bool) -> np.ndarray:
        if late:
            await asyncio.sleep(self.replicas.delay_s)
        return np.asarray(await asyncio.to_thread(self.inner.predict, obs, candidate[None]))

    def predict_each(
        self, obs: Observation, candidates: np.ndarray, deadline_s: float | None = None
    ) -> Sequence[Awaitable[np.ndarray]]:
        cands = np.asarray(candidates)
        late = self._route(obs, cands)
        return [self._one(obs, c, bool(s)) for c, s in zip(cands, late, strict=True)]

    def join(self, parts: Sequence[Any]) -> np.ndarray:
        return np.concatenate([np.asarray(p) for p in parts])

    async def predict(self, obs: Observation, candidates: np.ndarray) -> np.ndarray:
        cands = np.asarray(candidates)
        if self._route(obs, cands).any():
            await asyncio.sleep(self.replicas.delay_s)
        return np.asarray(await asyncio.to_thread(self.inner.predict, obs, cands))

    def close(self) -> None:
        self.inner.close()


def episode_counts(routes: dict[int, tuple[int, int]], fallbacks: Sequence[bool]) -> dict[str, int]:
    """An episode's ``slow_steps`` (re-plans with a request on a slow replica) and
    ``fell_back_with_two_fast`` (re-plans that fell back although two or more requests went to fast
    replicas), from its :meth:`SlowReplicaWorldModel.take_routes` and per re-plan fallback flags."""
    return {
        "slow_steps": sum(fast < sent for fast, sent in routes.values()),
        "fell_back_with_two_fast": sum(
            bool(f) and routes.get(i, (0, 0))[0] >= 2 for i, f in enumerate(fallbacks)
        ),
    }
