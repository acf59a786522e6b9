"""The steering service's logic, free of any transport: sessions, limits, deadlines, counters, recording.

``SteeringService`` owns no model: it is handed a ``Steerer`` (whose models may live in this process or
behind Ray Serve handles), a :class:`~services.orchestrator.sessions.SessionStore` and a recorder. The gRPC
adapter (``grpc_service.py``) only translates protos to these calls and the small exceptions below to
status codes.

Deadlines: a step plans for ``min(session deadline - time already queued, caller's remaining deadline -
rpc_margin_s)``; the steering core keeps ``steering.deadline_margin_s`` of that for encoding the reply.
Admission: at most ``max_concurrent_steps`` steps plan at once per process, at most
``max_queued_steps`` wait for a slot (each no longer than its own budget); anything beyond is refused at
once with :class:`ResourceExhausted` -- the queue is never unbounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
import time
import zlib
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any

from services.common.types import Observation
from services.observability import logs as obs_logs
from services.observability import metrics as obs_metrics
from services.orchestrator.sessions import (
    SessionLimitReached,
    SessionOptions,
    SessionRecord,
    SessionStore,
    SessionStoreError,
)
from services.orchestrator.steerer import Steerer, StepFailed, StepOptions, StepResult

log = logging.getLogger(__name__)

OUTCOMES = ("unknown", "success", "failure")

# Knobs the settings object does not carry (yet): read with getattr so a later settings field takes over.
DEFAULTS = {
    "session_idle_timeout_s": 600.0,
    "max_concurrent_steps": 16,
    "max_queued_steps": 32,
    "min_deadline_s": 0.05,
    "rpc_margin_s": 0.05,
    "drain_grace_s": 10.0,
}


def resolve_knobs(orchestrator: Any, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """DEFAULTS, then same-named fields of ``settings.orchestrator`` where present, then ``overrides``."""
    unknown = set(overrides or {}) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown orchestrator setting(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    out = {k: getattr(orchestrator, k, v) for k, v in DEFAULTS.items()}
    out.update(overrides or {})
    return out


# ------------------------------------------------------------------------------------------ domain errors


def step_seed(session_seed: int, seq: int) -> int:
    """The policy's seed for step ``seq`` of a session: reproducible per (session seed, seq), distinct
    across steps, independent of which other sessions' steps share a batch."""
    return zlib.crc32(f"{int(session_seed)}|{int(seq)}".encode()) & 0x7FFFFFFF


class ServiceError(Exception):
    """Base of the errors the adapter maps to status codes. ``str(exc)`` is safe to send to a client."""


class InvalidArgument(ServiceError, ValueError):
    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class SessionNotFound(ServiceError):
    pass


class ResourceExhausted(ServiceError):
    pass


class DeadlineExceeded(ServiceError):
    pass


class Unavailable(ServiceError):
    pass


# ----------------------------------------------------------------------------------------------- values


@dataclass(frozen=True)
class SessionLimitsInfo:
    max_num_samples: int
    max_num_candidates: int
    min_deadline_s: float
    max_deadline_s: float
    idle_timeout_s: float


@dataclass(frozen=True)
class OpenedSession:
    session_id: str
    options: SessionOptions
    limits: SessionLimitsInfo
    action_horizon: int
    action_dim: int


@dataclass(frozen=True)
class StepReply:
    session_id: str
    seq: int
    result: StepResult
    steering: bool
    num_samples: int  # N actually sampled (1 when steering is off)
    dropped: int  # observations skipped since the previous chunk (streaming)
    queue_ms: float
    total_ms: float
    record: SessionRecord  # counters after this step


class _Limiter:
    """A semaphore with a bounded number of waiters; over it callers are refused immediately."""

    def __init__(self, max_concurrent: int, max_queued: int) -> None:
        self.max_concurrent, self.max_queued = int(max_concurrent), int(max_queued)
        self._sem = asyncio.Semaphore(self.max_concurrent)
        self.waiting = 0
        self.active = 0

    @contextlib.asynccontextmanager
    async def slot(self, wait_s: float) -> AsyncIterator[None]:
        if self._sem.locked():
            if self.waiting >= self.max_queued:
                raise ResourceExhausted(
                    f"server saturated: {self.active} steps planning, {self.waiting} queued "
                    f"(max_concurrent_steps={self.max_concurrent}, max_queued_steps={self.max_queued})"
                )
            self.waiting += 1
            try:
                async with asyncio.timeout(max(0.0, wait_s)):
                    await self._sem.acquire()
            except TimeoutError:
                raise ResourceExhausted("server saturated: no planning slot within the step's deadline") from None
            finally:
                self.waiting -= 1
        else:
            await self._sem.acquire()
        self.active += 1
        try:
            yield
        finally:
            self.active -= 1
            self._sem.release()


class _NullRecorder:
    enabled = False

    def open(self, *a: Any, **k: Any) -> None: ...
    def record_step(self, *a: Any, **k: Any) -> None: ...
    def finish(self, *a: Any, **k: Any) -> None: ...
    def pending_sessions(self, older_than_s: float = 0.0) -> list[str]:
        return []
    def drain(self, timeout: float | None = None) -> bool:
        return True
    def close(self) -> None: ...


# ---------------------------------------------------------------------------------------------- service


class SteeringService:
    def __init__(
        self,
        steerer: Steerer,
        store: SessionStore,
        settings: Any,
        recorder: Any = None,
        *,
        knobs: Mapping[str, Any] | None = None,
        monotonic: Any = time.monotonic,
    ) -> None:
        self.steerer, self.store, self.settings = steerer, store, settings
        self.orch, self.steering_defaults = settings.orchestrator, settings.steering
        self.recorder = recorder if recorder is not None else _NullRecorder()
        self._mono = monotonic
        self.knobs = resolve_knobs(self.orch, knobs)
        self.limiter = _Limiter(self.knobs["max_concurrent_steps"], self.knobs["max_queued_steps"])
        self.draining = False
        self._inflight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        policy = getattr(steerer, "policy", None)
        self.action_horizon = int(getattr(policy, "horizon", 0) or self.steering_defaults.horizon)
        self.action_dim = int(getattr(policy, "action_dim", 0) or 0)
        self._indexed_critic = callable(getattr(getattr(steerer, "critic", None), "compare_set", None))

    # ----------------------------------------------------------------------------------- sessions

    @property
    def limits(self) -> SessionLimitsInfo:
        o = self.orch
        return SessionLimitsInfo(
            max_num_samples=int(o.max_num_samples),
            max_num_candidates=int(o.max_num_candidates),
            min_deadline_s=float(self.knobs["min_deadline_s"]),
            max_deadline_s=float(o.max_deadline_s),
            idle_timeout_s=float(self.store.idle_timeout_s),
        )

    def resolve_options(self, requested: Mapping[str, Any]) -> SessionOptions:
        """Defaults for unset fields, the server's caps for set ones; nonsense is an :class:`InvalidArgument`."""
        s, lim = self.steering_defaults, self.limits
        unknown = set(requested) - set(SessionOptions.__dataclass_fields__)
        if unknown:
            raise InvalidArgument(f"options.{sorted(unknown)[0]}", "is not a session option")
        req = {k: v for k, v in requested.items() if v is not None}

        def positive_int(name: str) -> int | None:
            if name not in req:
                return None
            v = req[name]
            if isinstance(v, bool) or not isinstance(v, int):
                raise InvalidArgument(f"options.{name}", f"must be an integer, got {v!r}")
            if v < 1:
                raise InvalidArgument(f"options.{name}", f"must be >= 1, got {v}")
            return v

        task = str(req.get("task", ""))
        if len(task) > 2000:
            raise InvalidArgument("options.task", f"is {len(task)} characters, over the limit of 2000")
        for name in ("steering", "debias"):
            if name in req and not isinstance(req[name], bool):
                raise InvalidArgument(f"options.{name}", f"must be a boolean, got {req[name]!r}")
        n_req, k_req, e_req = positive_int("num_samples"), positive_int("num_candidates"), positive_int("execute_steps")
        n_asked = n_req if n_req is not None else s.num_samples
        if k_req is not None and k_req > n_asked:
            raise InvalidArgument("options.num_candidates", f"K={k_req} exceeds num_samples N={n_asked}")
        n = min(n_asked, lim.max_num_samples)
        k = min(k_req if k_req is not None else s.num_candidates, lim.max_num_candidates, n)
        e = min(e_req if e_req is not None else s.execute_steps, self.action_horizon)

        deadline = req.get("deadline_s", s.deadline_s)
        if isinstance(deadline, bool) or not isinstance(deadline, int | float) or not math.isfinite(deadline):
            raise InvalidArgument("options.deadline_s", f"must be a finite number of seconds, got {deadline!r}")
        if deadline <= 0:
            raise InvalidArgument("options.deadline_s", f"must be > 0, got {deadline}")
        deadline = min(max(float(deadline), lim.min_deadline_s), lim.max_deadline_s)

        seed = req.get("seed")
        if seed is None:
            seed = secrets.randbits(31)
        elif isinstance(seed, bool) or not isinstance(seed, int):
            raise InvalidArgument("options.seed", f"must be an integer, got {seed!r}")
        return SessionOptions(
            task=task,
            steering=bool(req.get("steering", True)),
            num_samples=int(n),
            num_candidates=int(k),
            deadline_s=deadline,
            execute_steps=int(e),
            debias=bool(req.get("debias", s.debias)),
            seed=int(seed),
        )

    async def open_session(self, options: Mapping[str, Any], client_name: str = "") -> OpenedSession:
        if self.draining:
            raise Unavailable("server is draining; open the session on another replica")
        opts = self.resolve_options(options)
        if len(client_name) > 256:
            raise InvalidArgument("client_name", f"is {len(client_name)} characters, over the limit of 256")
        now = time.time()
        rec = SessionRecord(session_id=secrets.token_urlsafe(16), options=opts, client_name=client_name,
                            created=now, last_seen=now)
        try:
            await self.store.create(rec, int(self.orch.max_sessions))
        except SessionLimitReached as exc:
            raise ResourceExhausted(f"too many open sessions: {exc}") from None
        except SessionStoreError as exc:
            raise Unavailable(str(exc)) from None
        self.recorder.open(rec)
        obs_logs.bind(rec.session_id)
        obs_metrics.session_opened(await self._live_sessions())
        log.info("session %s opened by %r: %s", rec.session_id, client_name, opts)
        return OpenedSession(rec.session_id, opts, self.limits, self.action_horizon, self.action_dim)

    async def get_session(self, session_id: str) -> SessionRecord:
        if not session_id:
            raise InvalidArgument("observation.session_id", "is required")
        try:
            rec = await self.store.get(session_id)
        except SessionStoreError as exc:
            raise Unavailable(str(exc)) from None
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
            raise Unavailable(str(exc)) from None
        if rec is None:
            raise SessionNotFound(f"unknown or expired session {session_id[:64]!r}")
        self.recorder.finish(rec, outcome)
        obs_logs.bind(session_id)
        obs_metrics.session_ended(outcome, await self._live_sessions())
        log.info("session %s ended (%s): %d steps, %d fallbacks, %d dropped", session_id, outcome,
                 rec.steps, rec.fallbacks, rec.dropped)
        return rec

    # -------------------------------------------------------------------------------------- steps

    def step_options(self, opts: SessionOptions, budget_s: float, seq: int | None = None) -> StepOptions:
        # Server settings first (StepOptions.from_settings maps every one), then what the session chose.
        return StepOptions.from_settings(self.steering_defaults).with_(
            seed=None if seq is None else step_seed(opts.seed, seq),
            steering=opts.steering,
            num_samples=opts.num_samples,
            num_candidates=opts.num_candidates,
            execute_steps=opts.execute_steps,
            deadline_s=budget_s,
            debias=opts.debias,
        )

    async def step(
        self,
        session_id: str,
        obs: Observation,
        *,
        received_at: float | None = None,
        deadline_at: float | None = None,
        dropped: int = 0,
        session: SessionRecord | None = None,
    ) -> StepReply:
        """Plan one observation. ``received_at``/``deadline_at`` are ``time.monotonic()`` instants: when the
        observation arrived and when the caller stops waiting (None: no caller deadline)."""
        t_recv = self._mono() if received_at is None else received_at
        obs_logs.bind(session_id, obs.seq)
        if self.draining:
            raise Unavailable("server is draining; reconnect to another replica")
        rec = session if session is not None else await self.get_session(session_id)
        if obs.seq < rec.last_seq:
            raise InvalidArgument("observation.seq", f"{obs.seq} is older than the session's last seq {rec.last_seq}")
        opts = rec.options

        def budget() -> float:
            b = opts.deadline_s - (self._mono() - t_recv)
            if deadline_at is not None:
                b = min(b, deadline_at - self._mono() - float(self.knobs["rpc_margin_s"]))
            return b

        if budget() <= self.steering_defaults.deadline_margin_s:
            raise DeadlineExceeded("the caller's deadline leaves no time to plan")
        self._enter()
        try:
            async with self.limiter.slot(budget()):
                t_plan = self._mono()
                b = budget()
                if b <= self.steering_defaults.deadline_margin_s:
                    raise DeadlineExceeded("the step's deadline passed while it waited for a planning slot")
                try:
                    result = await self.steerer.step(obs, self.step_options(opts, b, obs.seq))
                except StepFailed as exc:
                    if exc.kind == "deadline":
                        raise DeadlineExceeded(str(exc)) from None
                    raise Unavailable(str(exc)) from None
        finally:
            self._leave()
        try:
            updated = await self.store.record_step(session_id, seq=obs.seq, fallback=result.fallback, dropped=dropped)
        except SessionStoreError as exc:
            raise Unavailable(str(exc)) from None
        if updated is None:
            raise SessionNotFound(f"session {session_id[:64]!r} ended or expired during the step")
        reply = StepReply(
            session_id=session_id, seq=obs.seq, result=result, steering=opts.steering,
            num_samples=opts.num_samples if opts.steering else 1, dropped=dropped,
            queue_ms=(t_plan - t_recv) * 1e3, total_ms=(self._mono() - t_recv) * 1e3, record=updated,
        )
        self.recorder.record_step(updated, obs, reply)
        obs_metrics.observe_step(reply, debias=opts.debias, indexed_critic=self._indexed_critic)
        return reply

    async def _live_sessions(self) -> int | None:
        """Live sessions in the store, for the active-sessions gauge (None if the store cannot say)."""
        try:
            return int(await self.store.count())
        except Exception:
            return None

    # ------------------------------------------------------------------------------------ draining

    def _enter(self) -> None:
        self._inflight += 1
        self._idle.clear()

    def _leave(self) -> None:
        self._inflight -= 1
        if self._inflight == 0:
            self._idle.set()

    @property
    def inflight(self) -> int:
        return self._inflight

    def start_draining(self) -> None:
        """New sessions and steps are refused with :class:`Unavailable`; in-flight steps finish."""
        self.draining = True

    async def wait_idle(self, timeout: float) -> bool:
        try:
            async with asyncio.timeout(max(0.0, timeout)):
                await self._idle.wait()
            return True
        except TimeoutError:
            return False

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
