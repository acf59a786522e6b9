"""Pipelined (speculative) steering in the steering service: start planning seq ``s + 1`` from the world
model's predicted observation as soon as seq ``s`` is answered, and use that plan when the real
observation arrives within tolerance of the prediction (``speculation.py`` holds the table and the rule).

Rules that keep it safe:
- a speculation takes a planning slot only if one is free and nobody waits (``Limiter.try_hold``); a
  real step that finds no free slot cancels the oldest speculation, which frees its slot at once;
- a plan never answers an observation it was not checked against, and lives only in this replica's
  memory: another replica, a dropped observation or an eviction just means no speculation (``none``);
- on a hit the wait for the rest of the plan is bounded by the real step's own budget: past it the
  plan is cut and answers with its base sample (fallback ``speculation_deadline``), like a late step;
- the plan's own deadline is the one the real step will have: the session's deadline counted from when
  that observation is expected (the reply plus the session's last measured gap to its next observation),
  so a plan is not shed for a budget shorter than the robot's;
- a plan that fell back by itself (shed, late, a model error) is not used: the real observation is
  planned afresh (``none``, ``fell_back``), so a fallback is always the base draw for the real state;
- with ``min_hit_rate`` set, a session whose recent speculations mostly missed stops speculating
  (``none``, ``low_hit_rate``) but for a probe every ``PROBE_EVERY`` steps: a miss's plan is GPU work
  thrown away, which a loaded node pays for in robots;
- everything discarded is cancelled. A sync model's call already running on its thread cannot be
  interrupted: the fresh plan's call on that model queues behind it (docs/orchestrator.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Any

import numpy as np

from services.common.capabilities import NoObservationPredictor
from services.common.settings import SteeringSettings
from services.common.types import Observation
from services.orchestrator.admission import Limiter
from services.orchestrator.speculation import (
    HIT,
    MISS,
    NONE,
    Outcome,
    Speculation,
    Speculations,
    Tolerance,
    check,
)
from services.orchestrator.steerer import Steerer, StepOptions, StepResult

log = logging.getLogger(__name__)

HIT_WINDOW = 8  # the speculations a session's hit rate is taken over
MIN_CHECKED = 4  # the hit rate gates a session only once this many were checked
PROBE_EVERY = 4  # a gated session still speculates on every PROBE_EVERY-th seq, so its rate can recover


class Pipeline:
    def __init__(
        self,
        steerer: Steerer,
        limiter: Limiter,
        tolerance: Tolerance,
        *,
        margin_s: float = 0.05,
        monotonic: Callable[[], float] = time.monotonic,
        max_sessions: int = 4096,
        min_hit_rate: float = 0.0,
    ) -> None:
        self.steerer, self.limiter, self.tolerance = steerer, limiter, tolerance
        self.margin_s = float(margin_s)
        self._mono = monotonic
        self.table = Speculations(max_sessions)
        self._history: OrderedDict[str, _History] = OrderedDict()  # recent sessions only, like the table
        self._max_sessions = max_sessions
        self.min_hit_rate = float(min_hit_rate)
        self._no_predictor = False  # a Serve deployment said its backend predicts none: stop asking

    @classmethod
    def from_settings(
        cls,
        steerer: Steerer,
        limiter: Limiter,
        st: SteeringSettings,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> Pipeline:
        tolerance = Tolerance(
            st.speculate_state_tolerance, tuple(st.speculate_state_scale), st.speculate_image_tolerance
        )
        return cls(
            steerer,
            limiter,
            tolerance,
            margin_s=st.deadline_margin_s,
            monotonic=monotonic,
            min_hit_rate=st.speculate_min_hit_rate,
        )

    @property
    def available(self) -> bool:
        return self.steerer.caps.worldmodel.predicts_observation and not self._no_predictor

    # ------------------------------------------------------------------------------- after a reply

    async def start(
        self,
        session_id: str,
        obs: Observation,
        result: StepResult,
        options: StepOptions,
        previous: np.ndarray | None,
        images: bool,
    ) -> None:
        """Plan ``obs.seq + 1`` in the background from the predicted observation after the robot runs
        ``result``'s first ``execute_steps``, with ``options`` (the step options the fresh plan of that
        seq would have: its seed, the session's deadline); ``previous``: its seam tail."""
        seq = obs.seq + 1
        now = self._mono()
        seen = self._history.get(session_id)
        lead = min(seen.gap_s if seen else 0.0, options.deadline_s)
        options = options.with_(deadline_s=options.deadline_s + lead)
        if not self.available:
            self.table.put(session_id, Speculation(seq, now, reason="no_predictor"))
            return
        if self._gated(session_id, seq):
            self.table.put(session_id, Speculation(seq, now, reason="low_hit_rate"))
            return
        if not await self.limiter.try_hold():
            self.table.put(session_id, Speculation(seq, now, reason="busy"))
            return
        loop = asyncio.get_running_loop()
        prediction: asyncio.Future[Observation | None] = loop.create_future()
        cut = asyncio.Event()
        held = [True]

        def release() -> None:
            if held[0]:
                held[0] = False
                self.limiter.release_held()

        async def plan() -> StepResult:
            try:
                try:
                    predicted = await self.steerer.predict_observation(
                        obs, result.actions, result.execute_steps, images
                    )
                except Exception as exc:
                    self._no_predictor = self._no_predictor or isinstance(exc, NoObservationPredictor)
                    log.info("speculation for seq %d: the prediction failed: %s", seq, exc)
                    prediction.set_result(None)
                    raise
                prediction.set_result(predicted)
                return await self.steerer.step(predicted, options, interrupt=cut, previous=previous)
            finally:
                if not prediction.done():
                    prediction.set_result(None)
                release()

        task = asyncio.ensure_future(plan())
        task.add_done_callback(_retrieve)

        def cancel() -> None:
            task.cancel()
            release()  # at once: the slot is a real step's from now on, whatever the model thread does

        self.table.put(session_id, Speculation(seq, now, task, prediction, cancel=cancel, cut=cut))

    # ---------------------------------------------------------------------------------- on arrival

    def preempt(self) -> bool:
        """A real step found no free slot: cancel the oldest speculation still planning (its slot is
        free at once)."""
        oldest = self.table.oldest_running()
        if oldest is None:
            return False
        sid, spec = oldest
        self.table.take(sid)
        spec.cancel()
        self.table.put(sid, Speculation(spec.seq, spec.started_at, reason="preempted"))
        return True

    async def resolve(
        self,
        session_id: str,
        obs: Observation,
        t_recv: float,
        budget: Callable[[], float],
        images: Any = None,
    ) -> tuple[Outcome, StepResult | None]:
        """The speculation for ``obs`` (a real observation that arrived at ``t_recv``): on a hit its plan
        (awaited within ``budget()``), else None for the caller to plan afresh, and what to report."""
        spec = self.table.take(session_id)
        if spec is None:
            return Outcome(NONE, "first_step" if obs.seq == 0 else "not_found"), None
        if spec.seq != obs.seq:
            spec.cancel()
            return Outcome(NONE, "seq_gap"), None
        self._of(session_id).gap_s = max(0.0, t_recv - spec.started_at)
        if not spec.live:
            return Outcome(NONE, spec.reason), None
        try:
            predicted = await asyncio.wait_for(asyncio.shield(spec.prediction), self._left(budget))
            if predicted is None:
                spec.cancel()
                return Outcome(NONE, "no_predictor" if self._no_predictor else "failed"), None
            if self.tolerance.image > 0 and predicted.images and not obs.images and images is not None:
                obs = dataclasses.replace(obs, images=await images.decode_async())
            verdict = check(obs, predicted, self.tolerance)
            self._of(session_id).checked.append(verdict.hit)
            if not verdict.hit:
                spec.cancel()
                return Outcome(
                    MISS, verdict.reason, _finite(verdict.state_distance), verdict.image_distance
                ), None
            done, _ = await asyncio.wait({spec.task}, timeout=self._left(budget))
            cut_short = not done
            if cut_short:  # the caller's deadline came first: the plan answers with its base sample now
                spec.cut.set()
                await asyncio.wait({spec.task})
        except TimeoutError:
            spec.cancel()
            return Outcome(NONE, "failed"), None
        except asyncio.CancelledError:
            spec.cancel()
            raise
        if spec.task.cancelled() or spec.task.exception() is not None:
            return Outcome(NONE, "failed"), None
        result: StepResult = spec.task.result()
        if result.fallback and not cut_short:  # the plan fell back by itself: plan the real state
            return Outcome(NONE, "fell_back", verdict.state_distance, verdict.image_distance), None
        if cut_short and result.fallback_reason == "draining":
            result = dataclasses.replace(
                result,
                fallback_reason="speculation_deadline",
                fallback_detail="the step's deadline came before the speculative plan finished",
            )
        saved_s = min(t_recv - spec.started_at, result.timings_ms.get("total", 0.0) / 1e3)
        out = Outcome(HIT, "", verdict.state_distance, verdict.image_distance, max(0.0, saved_s) * 1e3)
        return out, result

    def _left(self, budget: Callable[[], float]) -> float:
        return max(0.0, budget() - self.margin_s)

    def _of(self, session_id: str) -> _History:
        """The session's history, made most recent (the least recent beyond ``max_sessions`` go)."""
        seen = self._history.pop(session_id, None) or _History()
        self._history[session_id] = seen
        while len(self._history) > self._max_sessions:
            self._history.popitem(last=False)
        return seen

    def _gated(self, session_id: str, seq: int) -> bool:
        """Whether this session's recent hit rate is below ``min_hit_rate`` (and ``seq`` is no probe)."""
        seen = self._history.get(session_id)
        if not self.min_hit_rate or seen is None or len(seen.checked) < MIN_CHECKED or seq % PROBE_EVERY == 0:
            return False
        return sum(seen.checked) / len(seen.checked) < self.min_hit_rate

    def drop(self, session_id: str) -> None:
        self.table.drop(session_id)
        self._history.pop(session_id, None)

    def cancel_all(self) -> None:
        self.table.clear()
        self._history.clear()


@dataclasses.dataclass
class _History:
    """What a session's past speculations tell the next: the last gap from a reply to the next
    observation (the robot's execution), and the last HIT_WINDOW checked ones (True: a hit)."""

    gap_s: float = 0.0
    checked: deque[bool] = dataclasses.field(default_factory=lambda: deque(maxlen=HIT_WINDOW))


def _finite(x: float) -> float:
    return x if math.isfinite(x) else -1.0


def _retrieve(task: asyncio.Task[Any]) -> None:
    """A discarded plan's exception is expected (cancelled, failed prediction): read, so asyncio does not
    log it as never retrieved."""
    if not task.cancelled():
        task.exception()
