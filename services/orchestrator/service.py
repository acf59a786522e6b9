"""The steering service's logic, free of any transport: sessions, limits, deadlines, counters, recording.

``SteeringService`` owns no model: it is handed a ``Steerer`` (whose models may live in this process or
behind Ray Serve handles), a :class:`~services.orchestrator.sessions.SessionStore` and a recorder. The gRPC
adapter (``grpc_service.py``) only translates protos to these calls and the errors of ``errors.py`` to
status codes. Session options are resolved by ``options.py``, admission is ``admission.py``'s.

Deadlines: a step plans for ``min(session deadline - time already queued, caller's remaining deadline -
rpc_margin_s)``; the steering core keeps ``steering.deadline_margin_s`` of that for encoding the reply.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import secrets
import time
from collections.abc import Callable, Mapping
from typing import Any

from services.common.capabilities import ModelsMetadata
from services.common.settings import Settings
from services.common.types import Observation
from services.observability import logs as obs_logs
from services.observability import metrics as obs_metrics
from services.orchestrator.admission import Limiter
from services.orchestrator.checks import check_gripper_dims, check_observation, check_task
from services.orchestrator.drain import InFlight
from services.orchestrator.errors import (
    DeadlineExceeded,
    InvalidArgument,
    ResourceExhausted,
    SessionNotFound,
    Unavailable,
)
from services.orchestrator.inputs import RobotSends, SessionInputs, check_robot, session_inputs
from services.orchestrator.options import SessionLimitsInfo, resolve_options, step_options
from services.orchestrator.pipelining import Pipeline
from services.orchestrator.recording import NullRecorder
from services.orchestrator.service_types import EncodedImages, OpenedSession, StepReply
from services.orchestrator.sessions import (
    SessionLimitReached,
    SessionOptions,
    SessionRecord,
    SessionStore,
    SessionStoreError,
    StaleStep,
)
from services.orchestrator.steerer import Steerer, StepFailed, StepOptions, StepResult
from services.orchestrator.tails import Tails

log = logging.getLogger(__name__)

OUTCOMES = ("unknown", "success", "failure")


# ---------------------------------------------------------------------------------------------- service


class SteeringService:
    def __init__(
        self,
        steerer: Steerer,
        store: SessionStore,
        settings: Settings,
        recorder: Any = None,
        *,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.steerer, self.store, self.settings = steerer, store, settings
        self.orch, self.steering_defaults = settings.orchestrator, settings.steering
        self.recorder = recorder if recorder is not None else NullRecorder()
        self._mono = monotonic
        self.limiter = Limiter(self.orch.max_concurrent_steps, self.orch.max_queued_steps)
        self._base_options = StepOptions.from_settings(settings.steering)
        self.tails = Tails()  # each session's unexecuted chunk tail, for seam-aware selection
        self.pipeline = Pipeline.from_settings(steerer, self.limiter, settings.steering, monotonic)
        self.draining = False
        self.steps = InFlight()
        self.models = ModelsMetadata()  # until start(): what the steering settings say
        self._described = False
        self._describing = asyncio.Lock()
        self._indexed_critic = steerer.caps.critic.indexed
        self._reads_images = True  # until the models say what they read
        self._decoding = asyncio.Semaphore(1)
        # Set when a drain's grace runs out: in-flight steps answer with their base sample at once. One
        # event per event loop (an asyncio.Event belongs to the loop that first waits on it).
        # The session store's last answer (False after an unreachable store); the health watcher reads it.
        self.store_ok = True
        self.store_trouble = asyncio.Event()

    async def start(self) -> None:
        """Ask the models what they read and produce, once (``Steerer.describe``; its camera check raises
        ``ValueError`` here, at start-up). OpenSession does it on first use when nobody called this."""
        async with self._describing:
            if not self._described:
                self.models = await self.steerer.describe()
                check_gripper_dims(self.steering_defaults.gripper_dims, self.models.policy.action_dim)
                self._reads_images = (
                    self.models.policy.observation_fields.images
                    or self.models.worldmodel.observation_fields.images
                    or self.steering_defaults.speculate_image_tolerance > 0  # compared to predicted ones
                )
                self._described = True

    @property
    def action_horizon(self) -> int:
        return self.models.policy.horizon or self.steering_defaults.horizon

    @property
    def action_dim(self) -> int:
        return self.models.policy.action_dim

    # ----------------------------------------------------------------------------------- sessions

    @property
    def limits(self) -> SessionLimitsInfo:
        return SessionLimitsInfo.of(self.orch, self.store.idle_timeout_s)

    def resolve_options(self, requested: Mapping[str, Any]) -> SessionOptions:
        """Defaults for unset fields, the server's caps for set ones (``options.resolve_options``)."""
        return resolve_options(requested, self.steering_defaults, self.limits, self.action_horizon)

    @property
    def inputs(self) -> SessionInputs:
        return session_inputs(self.models, self.settings.policy.control_hz)

    async def open_session(
        self, options: Mapping[str, Any], client_name: str = "", sends: RobotSends | None = None
    ) -> OpenedSession:
        if self.draining:
            raise Unavailable("server is draining; open the session on another replica")
        await self.start()
        opts = self.resolve_options(options)
        if opts.task:
            check_task(opts.task, self.models.policy, "options.task")
        check_robot(sends, self.inputs)
        if len(client_name) > 256:
            raise InvalidArgument("client_name", f"is {len(client_name)} characters, over the limit of 256")
        now = time.time()
        rec = SessionRecord(
            session_id=secrets.token_urlsafe(16),
            options=opts,
            client_name=client_name,
            created=now,
            last_seen=now,
        )
        try:
            await self.store.create(rec, int(self.orch.max_sessions))
        except SessionLimitReached as exc:
            raise ResourceExhausted(f"too many open sessions: {exc}") from None
        except SessionStoreError as exc:
            raise self._store_down(exc) from None
        self._store_up()
        self.recorder.open(rec)
        obs_logs.bind(rec.session_id)
        obs_metrics.session_opened(await self._live_sessions())
        log.info("session %s opened by %r: %s", rec.session_id, client_name, opts)
        return OpenedSession(
            rec.session_id,
            opts,
            self.limits,
            self.action_horizon,
            self.action_dim,
            self.models.worldmodel.cameras,
            self.inputs,
        )

    async def get_session(self, session_id: str) -> SessionRecord:
        if not session_id:
            raise InvalidArgument("observation.session_id", "is required")
        try:
            rec = await self.store.get(session_id)
        except SessionStoreError as exc:
            raise self._store_down(exc) from None
        self._store_up()
        if rec is None:
            raise SessionNotFound(f"unknown or expired session {session_id[:64]!r}")
        return rec

    async def end_session(self, session_id: str, outcome: str = "unknown") -> SessionRecord:
        if outcome not in OUTCOMES:
            raise InvalidArgument("outcome", f"must be one of {OUTCOMES}, got {outcome!r}")
        if not session_id:
            raise InvalidArgument("session_id", "is required")
        try:
            rec = await self.store.end(session_id)
        except SessionStoreError as exc:
            raise self._store_down(exc) from None
        if rec is None:
            raise SessionNotFound(f"unknown or expired session {session_id[:64]!r}")
        self.pipeline.drop(session_id)
        self.recorder.finish(rec, outcome)
        obs_logs.bind(session_id)
        obs_metrics.session_ended(outcome, await self._live_sessions())
        log.info(
            "session %s ended (%s): %d steps, %d fallbacks, %d dropped",
            session_id,
            outcome,
            rec.steps,
            rec.fallbacks,
            rec.dropped,
        )
        return rec

    # -------------------------------------------------------------------------------------- steps

    def step_options(
        self, opts: SessionOptions, budget_s: float, seq: int | None = None, flagged: int = 0
    ) -> StepOptions:
        return step_options(self._base_options, opts, budget_s, seq, flagged)

    async def step(
        self,
        session_id: str,
        obs: Observation,
        *,
        images: EncodedImages | None = None,
        received_at: float | None = None,
        deadline_at: float | None = None,
        dropped: int = 0,
        session: SessionRecord | None = None,
    ) -> StepReply:
        """Plan one observation. ``received_at``/``deadline_at`` are ``time.monotonic()`` instants: when the
        observation arrived and when the caller stops waiting (None: no caller deadline). ``images``: the
        observation's camera images still encoded (``obs.images`` then empty), decoded after admission
        and only when a model reads them.

        Order: the policy's checks on the observation, the session, the seq, admission (a planning slot),
        then the images, then the models; so a bad or refused step costs no decoding or model work. A
        speculating session's observation is first checked against the plan made ahead from the
        predicted one (``pipelining.py``): a hit needs no slot and no model call of its own."""
        t_recv = self._mono() if received_at is None else received_at
        obs_logs.bind(session_id, obs.seq)
        if self.draining:
            raise Unavailable("server is draining; reconnect to another replica")
        await self.start()
        check_observation(obs, self.models.policy)
        rec = session if session is not None else await self.get_session(session_id)
        if obs.seq < rec.last_seq:
            raise InvalidArgument(
                "observation.seq", f"{obs.seq} is older than the session's last seq {rec.last_seq}"
            )
        opts = rec.options

        def budget() -> float:
            b = opts.deadline_s - (self._mono() - t_recv)
            if deadline_at is not None:
                b = min(b, deadline_at - self._mono() - self.orch.rpc_margin_s)
            return b

        if budget() <= self.steering_defaults.deadline_margin_s:
            raise DeadlineExceeded("the caller's deadline leaves no time to plan")
        speculating = opts.speculate and opts.steering
        self.steps.enter()
        try:
            outcome, result, t_plan = None, None, self._mono()
            if speculating:
                outcome, result = await self.pipeline.resolve(session_id, obs, t_recv, budget, images)
            if result is None:
                obs, result, t_plan = await self._plan(session_id, obs, rec, budget, images)
            elif images is not None and self._reads_images:  # a hit: for the recording and the next plan
                async with self._decoding:
                    obs = dataclasses.replace(obs, images=await images.decode_async())
        finally:
            self.steps.leave()
        try:
            updated = await self.store.record_step(
                session_id, seq=obs.seq, fallback=result.fallback, dropped=dropped, flagged=result.flagged
            )
        except StaleStep as exc:
            raise InvalidArgument(
                "observation.seq", f"{exc}: another stream or call of this session is ahead of this one"
            ) from None
        except SessionStoreError as exc:
            raise self._store_down(exc) from None
        if updated is None:
            raise SessionNotFound(f"session {session_id[:64]!r} ended or expired during the step")
        if opts.uses_tail:
            self.tails.put(session_id, obs.seq, result.actions, result.execute_steps)
        reply = StepReply(
            session_id=session_id,
            seq=obs.seq,
            result=result,
            steering=opts.steering,
            num_samples=opts.num_samples if opts.steering else 1,
            dropped=dropped,
            queue_ms=(t_plan - t_recv) * 1e3,
            total_ms=(self._mono() - t_recv) * 1e3,
            record=updated,
            speculation=outcome,
        )
        self.recorder.record_step(updated, obs, reply, images=None if obs.images else images)
        obs_metrics.observe_step(reply, debias=opts.debias, indexed_critic=self._indexed_critic)
        if speculating and not self.draining:
            nxt = self.step_options(opts, opts.deadline_s, obs.seq + 1, updated.flagged).with_(pace=False)
            tail = result.actions[result.execute_steps :] if opts.uses_tail else None
            await self.pipeline.start(session_id, obs, result, nxt, tail, self._reads_images)
        return reply

    async def _plan(
        self,
        session_id: str,
        obs: Observation,
        rec: SessionRecord,
        budget: Callable[[], float],
        images: EncodedImages | None,
    ) -> tuple[Observation, StepResult, float]:
        """A fresh plan: a planning slot (a speculation's, when none is free), the images, the models."""
        if self.limiter.full:
            self.pipeline.preempt()  # a speculation never delays a real step
        async with self.limiter.slot(budget()):
            t_plan = self._mono()
            if images is not None and self._reads_images:
                async with self._decoding:  # one at a time: bounds the pixels being decoded at once
                    obs = dataclasses.replace(obs, images=await images.decode_async())
            b = budget()
            if b <= self.steering_defaults.deadline_margin_s:
                raise DeadlineExceeded("the step's deadline passed while it waited for a planning slot")
            try:
                opts = rec.options
                previous = self.tails.get(session_id, obs.seq) if opts.uses_tail else None
                result = await self.steerer.step(
                    obs,
                    self.step_options(opts, b, obs.seq, rec.flagged),
                    interrupt=self.steps.interrupt(),
                    previous=previous,
                )
            except StepFailed as exc:
                if exc.kind == "deadline":
                    raise DeadlineExceeded(str(exc)) from None
                raise Unavailable(str(exc)) from None
        return obs, result, t_plan

    # ------------------------------------------------------------------------- the session store

    def _store_down(self, exc: SessionStoreError) -> Unavailable:
        """The client's error for an unreachable store; tells the health watcher at once."""
        self.store_ok = False
        self.store_trouble.set()
        return Unavailable(f"{exc}; retry (another replica may reach it)")

    def _store_up(self) -> None:
        if not self.store_ok:
            self.store_trouble.set()  # the watcher confirms with a ping before health says SERVING

    async def _live_sessions(self) -> int | None:
        """Live sessions in the store, for the active-sessions gauge (None if the store cannot say)."""
        try:
            return int(await self.store.count())
        except Exception:
            return None

    # ------------------------------------------------------------------------------------ draining

    @property
    def inflight(self) -> int:
        return self.steps.count

    def start_draining(self) -> None:
        """New sessions and steps are refused with :class:`Unavailable`; in-flight steps finish."""
        self.draining = True
        self.pipeline.cancel_all()

    def cut_inflight(self) -> None:
        """The drain's grace ran out: steps past their policy stage answer with the base sample now
        (fallback ``draining``), steps still waiting for the policy are refused (UNAVAILABLE)."""
        self.steps.cut()

    async def wait_idle(self, timeout: float) -> bool:
        return await self.steps.wait_idle(timeout)

    async def sweep_recordings(self, older_than_s: float = 60.0) -> int:
        """Finish buffered recordings whose session no longer exists and that saw no step for
        ``older_than_s``: expired sessions (outcome "unknown") and sessions ended just before a crash (the
        outcome EndSession wrote into the buffer). Returns how many were handed to the recorder."""
        done = 0
        for sid in self.recorder.pending_sessions(older_than_s):
            try:
                alive = await self.store.get(sid)
            except SessionStoreError:
                return done
            if alive is None:
                self.recorder.finish(SessionRecord(session_id=sid, options=SessionOptions()), None)
                done += 1
        return done

    async def close(self) -> None:
        await asyncio.to_thread(self.recorder.drain, 30.0)
        self.recorder.close()
        await self.store.close()
