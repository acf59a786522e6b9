"""The steering step: sample N -> FPS to K -> predict terminal frames -> pairwise tournament -> winner.

Pure async logic (numpy + asyncio): no ray, grpc, fastapi or torch. The three models come in through their
one-verb interfaces (``services/common/capabilities.py``; which optional extensions each has is read once,
when the Steerer is built); each may be sync (run on its own single worker thread, which also keeps
MuJoCo/GL and torch state on one thread) or ``async def`` (awaited directly, e.g. a Ray Serve handle
adapter).

Deadline rule: a step always answers within its deadline. The policy's N samples come first; if the world
model or critic is late, fails, or returns malformed output, the step returns the base-policy draw
(candidate 0, an i.i.d. sample) flagged ``fallback`` with a reason code (``critic_deadline``,
``world_model_error``, ...) and a detail message. Only a policy that cannot answer at
all makes the step fail (``StepFailed``): there is then no action to fall back to.

Issue 19's options, each off by default (``StepOptions``): the adaptive trigger (candidates that barely
differ: candidate 0 at once, ``selection="skipped"``), the anytime tournament (a vote among the
candidates whose frames arrived by the world model's cut-off, ``selection="partial"``), seam-aware
selection and the conservative switch (``services/orchestrator/choice.py``).
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, cast

import numpy as np

from services.common.callables import call_model
from services.common.capabilities import (
    UNKNOWN,
    Capabilities,
    Critic,
    FrameRef,
    IncrementalWorldModel,
    ModelMetadata,
    ModelsMetadata,
    ObservationPredictor,
    Policy,
    WorldModel,
    pair_query,
)
from services.common.deadlines import WouldMissDeadline
from services.common.types import Observation
from services.orchestrator.anytime import arrivals
from services.orchestrator.bounded import Interrupted, bounded, check_frames
from services.orchestrator.choice import carried, conservative, in_k, seam_distances, seam_winner
from services.orchestrator.pacing import Pacer
from services.orchestrator.selection import (
    TournamentResult,
    chunk_distances,
    dimension_weights,
    farthest_point_sample,
    rank,
)
from services.orchestrator.step import StepFailed, StepOptions, StepResult


class _Stage:
    """Tracks which stage a step is in, so a deadline names the model that was late."""

    def __init__(self) -> None:
        self.name = "policy"


class Steerer:
    def __init__(
        self,
        policy: Policy,
        worldmodel: WorldModel | None,
        critic: Critic | None,
        options: StepOptions | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy, self.worldmodel, self.critic = policy, worldmodel, critic
        self.options = options or StepOptions()
        self._clock = clock
        self._executors: dict[str, ThreadPoolExecutor] = {}
        self.caps = Capabilities.of(policy, worldmodel, critic)
        # What the critic stage has been taking, as TCP estimates a round trip (smoothed mean and mean
        # deviation, seconds): the world model is told the step's time left minus mean + 2 x deviation,
        # so a step admitted at the edge of its deadline still leaves the critic its time.
        self._critic_s = self._critic_dev_s = 0.0
        self._pacer = Pacer(self.options.pace_window)

    async def step(
        self,
        obs: Observation,
        options: StepOptions | None = None,
        *,
        interrupt: asyncio.Event | None = None,
        previous: np.ndarray | None = None,
    ) -> StepResult:
        """Plan one observation. ``interrupt`` set (a server shutting down): a step that has its base
        sample answers with it at once (fallback ``draining``); one still waiting for the policy fails
        (``StepFailed("draining")``). ``previous``: the previous chunk's actions the robot has not
        executed (``[L, D]``), for seam-aware selection and carried skips; None: no seam term this step."""
        opt = options or self.options
        t0 = self._clock()
        deadline = t0 + opt.deadline_s - opt.deadline_margin_s
        timings: dict[str, float] = {}
        n = opt.num_samples if opt.steering else 1
        samples = await self._sample(obs, n, deadline, timings, opt.seed, interrupt)
        if not opt.steering:
            return self._finish(t0, timings, samples[0], opt, chosen=0, fallback=False, reason="")
        if self.worldmodel is None or self.critic is None:
            return self._finish(
                t0,
                timings,
                samples[0],
                opt,
                0,
                True,
                "no_models",
                detail="no world model or critic configured",
            )

        t = self._clock()
        weights = dimension_weights(samples.shape[2], opt.gripper_dims, opt.gripper_weight)
        dist = chunk_distances(samples, weights)
        idx = farthest_point_sample(samples, opt.num_candidates, weights, dist)
        cands = samples[idx]
        spread = float(dist[np.ix_(idx, idx)].max())  # fps_spread, read off the matrix FPS picked from
        seams = seam_distances(cands, previous, weights) if opt.seam != "off" else None
        timings["fps"] = (self._clock() - t) * 1e3
        known: dict[str, Any] = dict(idx=idx, cands=cands, fps_spread=spread, seam_distances=seams)
        # They barely differ (the tournament could only pick a near twin of 0), or the choice is unlikely
        # to matter: no world model and critic; candidate 0, or the one continuing the previous chunk.
        # A step the trigger flags with trigger_k >= 2 is "reduced" instead: a tournament among FPS's first
        # trigger_k picks (candidate 0 and the farthest from it, ...), fewer videos and critic pairs.
        used = len(cands)
        if opt.flags(obs, dist, cands, weights, spread):
            if opt.trigger_k < 2:
                pick = carried(cands, previous, weights) if opt.skip_carry else 0
                return self._finish(
                    t0, timings, cands[pick], opt, pick, False, "", selection="skipped", **known
                )
            used = min(opt.trigger_k, len(cands))

        stage = _Stage()
        try:
            frames, result, arrived = await bounded(
                self._select(obs, cands[:used], opt, stage, timings, deadline),
                max(0.0, deadline - self._clock()),
                interrupt,
            )
        except Interrupted:
            return self._finish(
                t0,
                timings,
                cands[0],
                opt,
                0,
                True,
                "draining",
                detail=f"the server is shutting down; {stage.name} had not answered",
                **known,
            )
        except WouldMissDeadline as exc:
            return self._finish(
                t0, timings, cands[0], opt, 0, True, f"{stage.name}_shed", detail=f"{exc}"[:300], **known
            )
        except TimeoutError:
            return self._finish(
                t0,
                timings,
                cands[0],
                opt,
                0,
                True,
                f"{stage.name}_deadline",
                detail=f"{stage.name} did not answer within the step deadline",
                **known,
            )
        except Exception as exc:  # a model failure must never stall or crash the robot's step
            return self._finish(
                t0,
                timings,
                cands[0],
                opt,
                0,
                True,
                f"{stage.name}_error",
                detail=f"{type(exc).__name__}: {exc}"[:300],
                **known,
            )
        # A partial step: the anytime cut-off dropped some; a reduced one: the trigger asked for fewer.
        selection = "partial" if arrived else ""
        if used < len(cands):  # the result in the K candidates' places (NaN for those not predicted)
            selection, arrived = selection or "reduced", arrived or tuple(range(used))
            result = in_k(result, range(used), len(cands))
        winner = seam_winner(result, seams, opt.seam, opt.seam_weight)
        chosen, margin, kept = conservative(result.pairwise, winner, opt.switch_delta)
        if opt.pace:
            now = self._clock()
            hold = self._pacer.hold_s(now - t0, deadline - now)
            if hold > 0:
                await asyncio.sleep(hold)
            timings["pace"] = hold * 1e3
        return self._finish(
            t0,
            timings,
            cands[chosen],
            opt,
            chosen,
            False,
            "",
            frames=frames,
            result=result,
            selection=selection,
            arrived=arrived,
            switch_margin=margin,
            kept_base=kept,
            **known,
        )

    async def _sample(
        self,
        obs: Observation,
        n: int,
        deadline: float,
        timings: dict[str, float],
        seed: int | None = None,
        interrupt: asyncio.Event | None = None,
    ) -> np.ndarray:
        t = self._clock()
        fn: Callable[..., Any] = self.policy.sample
        if seed is not None and self.caps.policy.seeded:
            fn = functools.partial(fn, seed=int(seed))
        try:
            out = await bounded(self._call("policy", fn, obs, n), max(0.0, deadline - t), interrupt)
        except Interrupted:
            raise StepFailed("draining", "the server is shutting down before the policy answered") from None
        except TimeoutError as exc:
            raise StepFailed("deadline", "policy did not answer within the step deadline") from exc
        except Exception as exc:
            raise StepFailed("error", f"policy failed: {type(exc).__name__}: {exc}") from exc
        timings["policy"] = (self._clock() - t) * 1e3
        samples = np.asarray(out)
        if samples.ndim != 3 or samples.shape[0] != n or not np.all(np.isfinite(samples)):
            raise StepFailed("error", f"policy returned malformed samples of shape {samples.shape}")
        return samples

    async def _select(
        self,
        obs: Observation,
        cands: np.ndarray,
        opt: StepOptions,
        stage: _Stage,
        timings: dict[str, float],
        deadline: float,
    ) -> tuple[np.ndarray | FrameRef, TournamentResult, tuple[int, ...]]:
        """The frames, the tournament over all K, and (a partial step) the positions that arrived."""
        assert self.worldmodel is not None and self.critic is not None  # step() checked both
        critic, indexed = self.critic, self.caps.critic.indexed
        k = len(cands)
        stage.name = "world_model"
        t = self._clock()
        arrived: tuple[int, ...] = ()
        if opt.anytime and self.caps.worldmodel.incremental:
            frames, arrived = await self._predict_each(obs, cands, opt, deadline)
        else:
            predict: Callable[..., Any] = self.worldmodel.predict
            if self.caps.worldmodel.deadline_aware and opt.shed:
                reserve = self._critic_s + 2.0 * self._critic_dev_s
                predict = functools.partial(predict, deadline_s=max(0.0, deadline - t - reserve))
            frames = await self._call("world_model", predict, obs, cands)
        timings["world_model"] = (self._clock() - t) * 1e3
        voted = len(arrived) or k
        checked = check_frames(frames, voted, by_reference_ok=indexed)

        stage.name = "critic"
        t = self._clock()

        async def ask(a: np.ndarray, b: np.ndarray) -> Any:
            verb, args = pair_query(critic, indexed, obs.task, checked, a, b)
            return await self._call("critic", verb, *args)

        result = await rank(voted, ask, debias=opt.debias)
        critic_s = self._clock() - t
        if self._critic_s == 0.0:
            self._critic_s, self._critic_dev_s = critic_s, critic_s / 2
        else:
            self._critic_dev_s = 0.75 * self._critic_dev_s + 0.25 * abs(self._critic_s - critic_s)
            self._critic_s = 0.875 * self._critic_s + 0.125 * critic_s
        timings["critic"] = critic_s * 1e3
        return checked, (in_k(result, arrived, k) if arrived else result), arrived

    async def _predict_each(
        self, obs: Observation, cands: np.ndarray, opt: StepOptions, deadline: float
    ) -> tuple[Any, tuple[int, ...]]:
        """The anytime world-model stage: the candidates' frames as they arrive, until the cut-off that
        leaves the critic its usual time (a quarter of what is left before the critic has been timed).
        Any two that arrived make a vote, candidate 0 among them or not (a slow replica holding the base
        draw must not cost the step: the others are draws of the same policy). With fewer than two in
        there is nothing to vote on: candidate 0's error, else another's, else TimeoutError (the step's
        fallback)."""
        wm = cast(IncrementalWorldModel, self.worldmodel)
        left = deadline - self._clock()
        # Never under a tenth of what is left: the join, the thread hops and a loaded host cost time too.
        timed = self._critic_s + 2.0 * self._critic_dev_s
        reserve = max(timed, 0.1 * left) if self._critic_s > 0 else 0.25 * left
        cutoff = max(0.0, left - reserve)
        parts = wm.predict_each(obs, cands, deadline_s=cutoff if opt.shed else None)
        need = min(2, len(cands))
        got, errors = await arrivals(parts, cutoff, need=need)
        if len(got) < need:
            if errors:
                raise errors.get(0, next(iter(errors.values())))
            raise TimeoutError
        arrived = sorted(got)
        frames = wm.join([got[i] for i in arrived])
        return frames, (tuple(arrived) if len(arrived) < len(cands) else ())

    async def predict_observation(
        self, obs: Observation, chunk: np.ndarray, steps: int, images: bool = False
    ) -> Observation:
        """The world model's prediction of the observation after ``chunk[:steps]`` (an
        :class:`ObservationPredictor`, on the world model's own thread), for pipelined steering.
        ``ValueError`` when the world model predicts none."""
        if self.worldmodel is None or not self.caps.worldmodel.predicts_observation:
            raise ValueError("the world model does not predict observations")
        wm = cast(ObservationPredictor, self.worldmodel)
        out = await self._call("world_model", wm.predict_observation, obs, chunk, int(steps), bool(images))
        if not isinstance(out, Observation):
            raise ValueError(f"predict_observation returned {type(out).__name__}, not an Observation")
        return out

    async def describe(self) -> ModelsMetadata:
        """What the three models read and produce (each asked on its own thread, or awaited), after the
        critic has checked the world model's camera: a camera it was not trained on fails here, at
        start-up, not as every step's fallback. ``ValueError`` then."""

        async def one(name: str, model: Any, described: bool) -> ModelMetadata:
            meta = await self._call(name, model.metadata) if described else UNKNOWN
            return meta if isinstance(meta, ModelMetadata) else UNKNOWN

        caps = self.caps
        meta = ModelsMetadata(
            policy=await one("policy", self.policy, caps.policy.described),
            worldmodel=await one("world_model", self.worldmodel, caps.worldmodel.described),
            critic=await one("critic", self.critic, caps.critic.described),
        )
        if caps.critic.camera_checked and meta.worldmodel.camera:
            await self._call("critic", self.critic.check_camera, meta.worldmodel.camera)  # type: ignore[union-attr]
        return meta

    async def _call(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        pool = self._executors.get(name)
        if pool is None:  # starts no thread until a sync model is called
            pool = self._executors[name] = ThreadPoolExecutor(1, thread_name_prefix=f"steer-{name}")
        return await call_model(fn, *args, executor=pool)

    def _finish(
        self,
        t0: float,
        timings: dict[str, float],
        chunk: np.ndarray,
        opt: StepOptions,
        chosen: int,
        fallback: bool,
        reason: str,
        detail: str = "",
        idx: np.ndarray | None = None,
        cands: np.ndarray | None = None,
        frames: np.ndarray | FrameRef | None = None,
        result: TournamentResult | None = None,
        **more: Any,
    ) -> StepResult:
        timings["total"] = (self._clock() - t0) * 1e3
        return StepResult(
            actions=np.asarray(chunk, dtype=np.float32),
            execute_steps=min(opt.execute_steps, chunk.shape[0]),
            chosen_index=chosen,
            fallback=fallback,
            fallback_reason=reason,
            fallback_detail=detail,
            timings_ms=dict(timings),
            candidate_indices=idx,
            candidates=cands,
            frames=frames,
            result=result,
            **more,
        )

    def close(self) -> None:
        for pool in self._executors.values():
            pool.shutdown(wait=False, cancel_futures=True)
        self._executors.clear()
