"""Latency-model backends: the policy, world model and critic as sleeps that follow a :class:`CostModel`.

They return correctly shaped outputs (``[n, H, D]`` float32 chunks, ``[K, s, s, 3]`` uint8 frames, ``[P]``
probabilities) and cost no CPU while they "compute" (``asyncio.sleep``), so the orchestrator's scheduling,
admission and fallback can be load-tested on a laptop. Every method is ``async def``: the steering core
awaits them on its event loop, so concurrent steps overlap exactly as they would on real GPUs.

* The policy and the critic are serial batch servers: requests arriving while one batch runs (or within
  ``batch_wait_s`` of the first) form the next batch, up to ``*_max_batch``; one batch costs
  ``policy_s(B)`` / ``critic_s(B)``. With ``stats_file`` set each keeps its batch-size histogram beside it
  (``batches_file``), which is how the load test reads the batches that formed in another process. A serving batch queue in front of them (the embedded stack's
  ``services/orchestrator/batched.py``, the Serve deployments) hands them its own batches instead
  (``sample_many``, ``compare_sets``), which run on the same serial GPU at the same cost.
* The world model places each step's K videos on a first-come-first-served pool of ``gpus`` slots (a
  video holds ``gpus_per_video`` of them for ``video_s``). A step the orchestrator gives up on (deadline)
  is cancelled and releases its slots at once. The pool integrates busy slot-seconds; with
  ``stats_file`` set it writes them there every 0.1 s (JSON), which is how the load test reads the GPU-slot
  utilisation of a server in another process.

Registered as backend ``"latency"`` of each factory by :func:`register`; the section's ``path`` is the cost
model's JSON file (:meth:`CostModel.write`; empty = the ``paper-a100`` defaults).
"""

from __future__ import annotations

import asyncio
import heapq
import json
import os
import time
from collections import Counter
from collections.abc import Awaitable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.common.capabilities import ModelMetadata
from services.common.deadlines import WouldMissDeadline
from services.common.settings import WorldModelSettings
from services.common.types import Observation
from services.loadtest.costmodel import CostModel
from services.loadtest.servers import Batcher, Serial, SlotPool
from services.orchestrator.choice import fps_spread
from services.orchestrator.selection import dimension_weights, farthest_point_sample

BACKEND = "latency"


def batches_file(stats_file: str, model: str) -> Path:
    """Where a latency policy or critic with ``stats_file`` set keeps its batch-size histogram (JSON)."""
    return Path(f"{stats_file}.{model}")


def _write_batches(cost: CostModel, model: str, sizes: Counter[int]) -> None:
    if not cost.stats_file:
        return
    path = batches_file(cost.stats_file, model)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps({str(k): v for k, v in sizes.items()}))
    os.replace(tmp, path)  # readers never see a half-written file


def _check_pairs(k: int, a_idx: Any, b_idx: Any) -> None:
    a, b = np.asarray(a_idx), np.asarray(b_idx)
    if (
        a.shape != b.shape
        or a.ndim != 1
        or (a.size and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= k))
    ):
        raise ValueError(f"a_idx/b_idx must be equal-length index vectors into {k} frames")


async def _sleep(model_s: float, scale: float) -> None:
    await asyncio.sleep(model_s * scale)


class _SerialGpu:
    """The one GPU a latency policy or critic runs its batches on, one at a time, and the batch sizes
    it ran (in ``stats`` and, with ``stats_file``, in its histogram file)."""

    def __init__(self, cost: CostModel, model: str) -> None:
        self.cost, self.model = cost, model
        self._serial = Serial()
        self.batches = self.requests = 0
        self.sizes: Counter[int] = Counter()  # batch size -> batches of that size the GPU ran

    async def run(self, size: int, model_s: float) -> None:
        async with self._serial.held():
            self.batches += 1
            self.requests += size
            self.sizes[size] += 1
            await _sleep(model_s, self.cost.time_scale)
        _write_batches(self.cost, self.model, self.sizes)

    def stats(self) -> dict[str, Any]:
        return {
            "batches": self.batches,
            "requests": self.requests,
            "mean_batch": self.requests / self.batches if self.batches else 0.0,
        }


class LatencyPolicy:
    """``sample(obs, n)`` -> float32 ``[n, horizon, action_dim]`` after ``policy_s(batch)``."""

    def __init__(self, cost: CostModel, seed: int = 0) -> None:
        self.cost = cost
        self.horizon, self.action_dim = cost.horizon, cost.action_dim
        self._rng = np.random.default_rng(seed)
        self._batcher = Batcher(self._run, cost.policy_max_batch, cost.batch_wait_s * cost.time_scale)
        self._gpu = _SerialGpu(cost, "policy")

    async def _run(self, ns: list[int]) -> list[np.ndarray]:
        await self._gpu.run(len(ns), self.cost.policy_s(len(ns)))
        return [self._chunks(n) for n in ns]

    def _chunks(self, n: int) -> np.ndarray:
        """``n`` noise chunks; with ``spread_quantiles``, scaled about their mean so that FPS's K = 5 of
        them lie as far apart as a spread drawn from those quantiles (FPS is scale-equivariant)."""
        c = self._rng.uniform(-1, 1, (n, self.horizon, self.action_dim))
        q = self.cost.spread_quantiles
        if q and n >= 2:
            target = float(np.interp(self._rng.uniform(), [p for p, _ in q], [v for _, v in q]))
            w = dimension_weights(self.action_dim)
            now = fps_spread(c[farthest_point_sample(c, min(5, n), w)], w)
            mean = c.mean(axis=0)
            c = mean + (c - mean) * (target / now)
        return c.astype(np.float32)

    async def sample_many(
        self, observations: Sequence[Any], n: int, seeds: Sequence[int | None] | None = None
    ) -> np.ndarray:
        """A batch a serving queue formed: ``[M, n, H, D]`` after ``policy_s(M)``, on the same serial GPU
        as :meth:`sample`'s own batches (``seeds`` are taken and ignored: the chunks are noise anyway)."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        if not observations:
            raise ValueError("need at least one observation")
        return np.stack(await self._run([int(n)] * len(observations)))

    def metadata(self) -> ModelMetadata:
        return ModelMetadata(horizon=self.horizon, action_dim=self.action_dim)

    async def sample(self, obs: Any, n: int) -> np.ndarray:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        return await self._batcher.submit(int(n))

    def stats(self) -> dict[str, Any]:
        return self._gpu.stats()


def advance_state(state: np.ndarray, chunk: np.ndarray, steps: int) -> np.ndarray:
    """The load test's stand-in dynamics, shared by its robots and the latency world model's predicted
    observation: a ``[T, S]`` history rolls forward one row, the new row the last plus a small multiple of
    the executed actions' mean (tiled over S); an ``[S]`` state is that row. What a hit or a miss then
    depends on is only the noise a robot adds (``CostModel.spec_miss_rate``)."""
    x = np.asarray(state, np.float32)
    a = np.asarray(chunk, np.float32)
    if a.ndim != 2 or not 1 <= int(steps) <= a.shape[0]:
        raise ValueError(f"chunk must be [H, D] with 1 <= steps <= H, got {a.shape}, {steps}")
    last = x[-1] if x.ndim == 2 else x
    row = last + 0.01 * np.resize(a[: int(steps)].mean(axis=0), last.shape).astype(np.float32)
    return np.concatenate([x[1:], row[None]]) if x.ndim == 2 else row


class LatencyWorldModel:
    """``predict(obs, candidates [K, H, D])`` -> uint8 ``[K, s, s, 3]`` once all K videos have run on the
    slot pool (frame k is filled with the value k, so a test can tell the candidates apart).
    ``predict_observation`` (an ObservationPredictor, for pipelined steering) costs no GPU time: a video
    model's prediction of the chosen candidate's frame at ``execute_steps`` is part of the video it
    already made."""

    def __init__(self, cost: CostModel, shed: bool = True) -> None:
        self.cost, self.shed = cost, shed
        self.pool = SlotPool(cost.gpus)
        self.videos = self.cancelled = self.steps = self.refused = 0
        self._ends: dict[int, float] = {}  # running video -> when it ends (monotonic, real seconds)
        self._writer: asyncio.Task[None] | None = None

    async def _video(self) -> None:
        g = self.cost.gpus_per_video
        await self.pool.acquire(g)
        key = id(asyncio.current_task())
        self._ends[key] = time.monotonic() + self.cost.video_s * self.cost.time_scale
        try:
            await _sleep(self.cost.video_s, self.cost.time_scale)
            self.videos += 1
        except asyncio.CancelledError:
            self.cancelled += 1
            raise
        finally:
            self._ends.pop(key, None)
            self.pool.release(g)

    def projected_s(self, k: int) -> float:
        """Real seconds until ``k`` videos submitted now would all be done, first come first served behind
        the running and queued ones (a video holds ``gpus_per_video`` slots; slots counted in those units)."""
        g, now, dur = self.cost.gpus_per_video, time.monotonic(), self.cost.video_s * self.cost.time_scale
        units = self.pool.slots // g
        free_at = sorted(self._ends.values())[:units]
        free_at += [now] * (units - len(free_at))
        heapq.heapify(free_at)
        done = now
        for _ in range(self.pool.waiting() + k):
            start = max(heapq.heappop(free_at), now)
            done = start + dur
            heapq.heappush(free_at, done)
        return done - now

    async def predict(self, obs: Any, candidates: np.ndarray, deadline_s: float | None = None) -> np.ndarray:
        c = np.asarray(candidates)
        if c.ndim != 3 or c.shape[0] < 1:
            raise ValueError(f"candidates must be [K, H, D] with K >= 1, got {c.shape}")
        self._start_stats()
        k = c.shape[0]
        if self.shed and deadline_s is not None:
            need = self.projected_s(k)
            if need > deadline_s:
                self.refused += 1
                raise WouldMissDeadline(
                    f"{k} videos would take {need / self.cost.time_scale:.1f} model s behind "
                    f"the queue; {deadline_s / self.cost.time_scale:.1f} model s left"
                )
        tasks = [asyncio.ensure_future(self._video()) for _ in range(k)]
        try:
            await asyncio.gather(*tasks)
        except BaseException:
            for t in tasks:
                t.cancel()
            raise
        self.steps += 1
        s = self.cost.frame_size
        return np.broadcast_to(np.arange(k, dtype=np.uint8)[:, None, None, None], (k, s, s, 3)).copy()

    def predict_each(
        self, obs: Any, candidates: np.ndarray, deadline_s: float | None = None
    ) -> list[Awaitable[np.ndarray]]:
        """The anytime tournament's form (an IncrementalWorldModel): one video per candidate, each frame
        as soon as its video is done. With shedding, a candidate whose video would end past the deadline,
        behind the queue and the candidates before it, is refused at once and never takes a GPU."""
        c = np.asarray(candidates)
        if c.ndim != 3 or c.shape[0] < 1:
            raise ValueError(f"candidates must be [K, H, D] with K >= 1, got {c.shape}")
        self._start_stats()
        k, s = c.shape[0], self.cost.frame_size
        late = [
            self.shed and deadline_s is not None and self.projected_s(i + 1) > deadline_s for i in range(k)
        ]

        async def one(i: int) -> np.ndarray:
            if late[i]:
                raise WouldMissDeadline(f"candidate {i}'s video would end after the deadline")
            await self._video()
            return np.full((1, s, s, 3), i, np.uint8)

        self.steps += 1
        self.refused += int(late[0])
        return [one(i) for i in range(k)]

    def predict_observation(
        self, obs: Any, chunk: np.ndarray, steps: int, images: bool = False
    ) -> Observation:
        """The observation after ``chunk[:steps]`` by :func:`advance_state`; with ``images`` the
        robot's camera images unchanged (the load test's robots send the same frame at every step)."""
        state = advance_state(obs.state, chunk, steps)
        return Observation(
            task=obs.task, state=state, images=dict(obs.images) if images else {}, seq=obs.seq + 1
        )

    def join(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(p) for p in parts])

    def stats(self) -> dict[str, Any]:
        return {
            "t": time.monotonic(),
            "slots": self.pool.slots,
            "busy_slot_s": self.pool.busy_slot_seconds(),
            "free": self.pool.free,
            "queued_videos": self.pool.queued,
            "videos": self.videos,
            "cancelled_videos": self.cancelled,
            "steps": self.steps,
            "refused_steps": self.refused,
            "time_scale": self.cost.time_scale,
        }

    def _start_stats(self) -> None:
        if self.cost.stats_file and (self._writer is None or self._writer.done()):
            self._writer = asyncio.get_running_loop().create_task(self._write_stats())

    async def _write_stats(self) -> None:
        path = Path(self.cost.stats_file)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        while True:
            tmp.write_text(json.dumps(self.stats()))
            os.replace(tmp, path)  # readers never see a half-written file
            await asyncio.sleep(0.1)


class LatencyCritic:
    """``compare_set`` / ``compare`` -> float64 ``[P]`` probabilities after ``critic_s(batch)``; one batch
    holds whole steps (all pairs of a step answered together, as the paper's critic does)."""

    def __init__(self, cost: CostModel, seed: int = 0) -> None:
        self.cost = cost
        self._rng = np.random.default_rng(seed)
        self._batcher = Batcher(self._run, cost.critic_max_batch, cost.batch_wait_s * cost.time_scale)
        self._gpu = _SerialGpu(cost, "critic")

    async def _run(self, pair_counts: list[int]) -> list[np.ndarray]:
        await self._gpu.run(len(pair_counts), self.cost.critic_s(len(pair_counts)))
        return [self._rng.uniform(0.0, 1.0, p) for p in pair_counts]

    async def compare_sets(
        self,
        tasks: Sequence[str],
        frames: Sequence[np.ndarray],
        a_idx: Sequence[np.ndarray],
        b_idx: Sequence[np.ndarray],
    ) -> list[np.ndarray]:
        """A batch of steps a serving queue formed (``BatchedCritic``): ``critic_s(len(tasks))``."""
        for f, a, b in zip(frames, a_idx, b_idx, strict=True):
            _check_pairs(len(f), a, b)
        return await self._run([int(np.asarray(a).size) for a in a_idx])

    async def compare_set(
        self, task: str, frames: np.ndarray, a_idx: np.ndarray, b_idx: np.ndarray
    ) -> np.ndarray:
        _check_pairs(len(frames), a_idx, b_idx)
        return await self._batcher.submit(int(np.asarray(a_idx).size))

    async def compare(self, task: str, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        if len(frames_a) != len(frames_b):
            raise ValueError(f"frames_a ({len(frames_a)}) and frames_b ({len(frames_b)}) differ in length")
        return await self._batcher.submit(len(frames_a))

    def stats(self) -> dict[str, Any]:
        return self._gpu.stats()


# ------------------------------------------------------------------------------------------- loaders
def load_policy(path: str | None = None, **_: Any) -> LatencyPolicy:
    return LatencyPolicy(CostModel.load(path))


def load_worldmodel(settings: WorldModelSettings, **_: Any) -> LatencyWorldModel:
    return LatencyWorldModel(CostModel.load(settings.path or None))


def load_critic(path: str | None = None, **_: Any) -> LatencyCritic:
    return LatencyCritic(CostModel.load(path))


def register() -> None:
    """Register ``"latency"`` with the three factories (idempotent)."""
    from services.critic import factory as critic_factory
    from services.policy import factory as policy_factory
    from services.worldmodel import factory as wm_factory

    policy_factory.register_backend(BACKEND, "services.loadtest.latency:load_policy", replace=True)
    wm_factory.register_backend(BACKEND, "services.loadtest.latency:load_worldmodel", replace=True)
    critic_factory.register_backend(BACKEND, "services.loadtest.latency:load_critic", replace=True)
