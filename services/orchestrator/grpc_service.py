"""The gRPC adapter: ``robocritic.v1.SteeringService`` protos <-> :class:`SteeringService` calls.

It holds no model and no session state (that is the service's and the session store's). Requests arrive
parsed (``rpc.add_servicer``); it checks them with the codec (every payload checked, nothing unpickled)
and decodes everything but the camera images, which stay encoded (``ProtoImages``) for the service to
decode after admission, and only if a model reads them; it calls the service and maps its small
exceptions to status codes (``rpc.status_for``). Clients never see a traceback: unexpected errors are
logged with a reference that the client's INTERNAL status quotes.

``Session`` (bidirectional): a reader task keeps only the newest observation that has not been planned
yet; an older one still waiting is dropped (not even decoded) and counted in the next chunk's
``dropped_observations``. The planner loop always answers the newest observation, so a robot that sends
faster than the server plans gets fresh plans instead of a growing backlog.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
import numpy as np

from services.common import codec
from services.common.pb.robocritic.v1 import observation_pb2, steering_pb2
from services.observability import logs as obs_logs
from services.observability import metrics as obs_metrics
from services.orchestrator.errors import InvalidArgument
from services.orchestrator.inputs import RobotSends, SessionInputs
from services.orchestrator.rpc import client_safe, status_for
from services.orchestrator.service import OpenedSession, SteeringService, StepReply
from services.orchestrator.sessions import SESSION_OPTIONS, SessionOptions

log = logging.getLogger(__name__)

_OUTCOMES = {
    steering_pb2.OUTCOME_UNKNOWN: "unknown",
    steering_pb2.OUTCOME_SUCCESS: "success",
    steering_pb2.OUTCOME_FAILURE: "failure",
}
_DECODE_IN_THREAD_PIXELS = 256 * 256  # decode bigger images off the event loop (what they decode to counts)


def options_from_proto(msg: steering_pb2.SessionOptions) -> dict[str, Any]:
    """The options the client set (``task`` always; the others are proto3 ``optional``: set or not)."""
    return {name: getattr(msg, name) for name in SESSION_OPTIONS if name == "task" or msg.HasField(name)}


def options_to_proto(o: SessionOptions) -> steering_pb2.SessionOptions:
    return steering_pb2.SessionOptions(**o.to_dict())


def sends_from_proto(request: steering_pb2.OpenSessionRequest) -> RobotSends | None:
    if not request.HasField("sends"):
        return None
    return RobotSends(cameras=tuple(request.sends.cameras), extras=tuple(request.sends.extras))


def inputs_to_proto(i: SessionInputs) -> steering_pb2.ModelInputs:
    return steering_pb2.ModelInputs(
        cameras=[
            steering_pb2.CameraInput(name=c.name, height=c.height, width=c.width, read_by=c.read_by)
            for c in i.cameras
        ],
        state_shape=list(i.state_shape),
        extras=list(i.extra_keys),
        image_encodings=list(i.image_encodings),
        control_hz=i.control_hz,
    )


def opened_to_proto(
    s: OpenedSession, payload: observation_pb2.PayloadLimits
) -> steering_pb2.OpenSessionResponse:
    lim = s.limits
    return steering_pb2.OpenSessionResponse(
        session_id=s.session_id,
        effective_options=options_to_proto(s.options),
        limits=steering_pb2.SessionLimits(
            payload=payload,
            max_num_samples=lim.max_num_samples,
            max_num_candidates=lim.max_num_candidates,
            min_deadline_s=lim.min_deadline_s,
            max_deadline_s=lim.max_deadline_s,
            idle_timeout_s=lim.idle_timeout_s,
        ),
        action_horizon=s.action_horizon,
        action_dim=s.action_dim,
        cameras=list(s.cameras),
        inputs=inputs_to_proto(s.inputs),
    )


def chunk_to_proto(reply: StepReply) -> steering_pb2.ActionChunk:
    r = reply.result
    steered = reply.steering and not r.fallback
    msg = steering_pb2.ActionChunk(
        seq=reply.seq,
        session_id=reply.session_id,
        execute_steps=r.execute_steps,
        chosen_index=r.chosen_index if steered else -1,
        fallback=r.fallback,
        fallback_reason=r.fallback_reason,
        fallback_detail=client_safe(r.fallback_detail, 300),
        dropped_observations=reply.dropped,
        selection=r.selection if steered else "",
    )
    msg.actions.CopyFrom(codec.tensor_to_proto(np.asarray(r.actions, np.float32), "actions"))
    tm = r.timings_ms
    msg.timings.CopyFrom(
        steering_pb2.StageTimings(
            policy_ms=tm.get("policy", 0.0),
            fps_ms=tm.get("fps", 0.0),
            world_model_ms=tm.get("world_model", 0.0),
            critic_ms=tm.get("critic", 0.0),
            total_ms=reply.total_ms,
            queue_ms=reply.queue_ms,
            pace_ms=tm.get("pace", 0.0),
            speculation_saved_ms=reply.speculation.saved_ms if reply.speculation else 0.0,
        )
    )
    if reply.speculation is not None:
        sp = reply.speculation
        msg.speculation, msg.speculation_reason = sp.result, sp.reason
        msg.diagnostics.speculation_state_distance = sp.state_distance
        if sp.image_distance is not None:
            msg.diagnostics.speculation_image_distance = sp.image_distance
    diag = msg.diagnostics
    diag.num_samples = reply.num_samples
    if r.candidate_indices is not None:
        diag.num_candidates = len(r.candidate_indices)
        diag.candidate_indices.extend(int(i) for i in r.candidate_indices)
    diag.fps_spread, diag.switch_margin, diag.kept_base = r.fps_spread, r.switch_margin, r.kept_base
    diag.arrived.extend(int(i) for i in r.arrived)
    if r.seam_distances is not None:
        diag.seam_distances.extend(float(d) for d in r.seam_distances)
    if r.result is not None:
        # A partial step's tournament is over the candidates that arrived (the core's is NaN elsewhere).
        pos = list(r.arrived) or list(range(len(r.result.votes)))
        diag.votes.extend(float(v) for v in r.result.votes[pos])
        pairwise = np.asarray(r.result.pairwise[np.ix_(pos, pos)], np.float32)
        diag.pairwise.CopyFrom(codec.tensor_to_proto(pairwise, "pairwise"))
    return msg


def _deadline_at(context: Any, now: float) -> float | None:
    left = context.time_remaining()
    return None if left is None else now + float(left)


class _Latest:
    """The newest not-yet-planned observation of one stream, and how many were skipped before it."""

    def __init__(self) -> None:
        self.item: tuple[observation_pb2.Observation, float] | None = None
        self.dropped = 0
        self.eof = False
        self.error: BaseException | None = None
        self.ready = asyncio.Event()

    def put(self, msg: observation_pb2.Observation, t: float) -> None:
        if self.item is not None:
            self.dropped += 1
        self.item = (msg, t)
        self.ready.set()

    async def take(self) -> tuple[observation_pb2.Observation, float, int] | None:
        while self.item is None and not self.eof:
            self.ready.clear()
            await self.ready.wait()
        if self.error is not None:
            raise self.error
        if self.item is None:
            return None
        (msg, t), d = self.item, self.dropped
        self.item, self.dropped = None, 0
        return msg, t, d


class ProtoImages:
    """An observation's camera images, checked up to their headers but not decoded: the service decodes
    them (``decode``) only when a model reads them, after the step is admitted; the recorder decodes
    the one it keeps on its own thread."""

    def __init__(
        self,
        msg: observation_pb2.Observation,
        limits: codec.CodecLimits,
        thread: ThreadPoolExecutor | None = None,
    ) -> None:
        self._msg, self._limits, self._thread = msg, limits, thread
        self.names: tuple[str, ...] = tuple(sorted(msg.images))
        self.encoded_bytes = sum(len(img.data) for img in msg.images.values())
        self.pixels = sum(int(img.width) * int(img.height) for img in msg.images.values())

    def decode(self, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        return codec.images_from_proto(self._msg, self._limits, names=names)

    async def decode_async(self) -> dict[str, np.ndarray]:
        if self.pixels > _DECODE_IN_THREAD_PIXELS:
            return await asyncio.get_running_loop().run_in_executor(self._thread, self.decode)
        return self.decode()


class SteeringServicer:
    """The methods of ``robocritic.v1.SteeringService``, registered by ``rpc.add_servicer`` (requests arrive
    parsed, a message that does not parse never reaches them)."""

    def __init__(
        self,
        service: SteeringService,
        limits: codec.CodecLimits,
        max_message_bytes: int = 0,
    ) -> None:
        self.service, self.limits = service, limits
        self.payload_limits = limits.to_proto(max_message_bytes)
        # Big images decode on this one thread (the service decodes one step's at a time): one malloc
        # arena holds their pixels, and what is freed is reused instead of pinned in many threads' arenas.
        self._decoder = ThreadPoolExecutor(1, thread_name_prefix="decode")

    def _intake(self, msg: observation_pb2.Observation) -> tuple[Any, ProtoImages | None]:
        """Every check on ``msg`` and everything but its images decoded (cheap: no pixel work before the
        step is admitted); the images stay encoded for the service to decode if a model reads them."""
        obs = codec.observation_from_proto(msg, self.limits, images=False)
        return obs, (ProtoImages(msg, self.limits, self._decoder) if msg.images else None)

    async def OpenSession(self, request: Any, context: Any) -> Any:
        try:
            opened = await self.service.open_session(
                options_from_proto(request.options), request.client_name, sends=sends_from_proto(request)
            )
            return opened_to_proto(opened, self.payload_limits)
        except Exception as exc:
            code, details = status_for(exc, "OpenSession")
        await context.abort(code, details)

    async def Step(self, request: Any, context: Any) -> Any:
        t = time.monotonic()
        obs_logs.bind(request.session_id or None, request.seq)
        try:
            if not request.session_id:
                raise InvalidArgument("observation.session_id", "is required by Step")
            obs, images = self._intake(request)
            reply = await self.service.step(
                request.session_id, obs, images=images, received_at=t, deadline_at=_deadline_at(context, t)
            )
            return chunk_to_proto(reply)
        except Exception as exc:
            code, details = status_for(exc, "Step")
        await context.abort(code, details)

    async def Session(self, request_iterator: Any, context: Any) -> Any:
        latest = _Latest()

        async def read() -> None:
            try:
                async for msg in request_iterator:
                    latest.put(msg, time.monotonic())
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                latest.error = exc
            finally:
                latest.eof = True
                latest.ready.set()

        reader = asyncio.create_task(read())
        session_id, record = "", None
        failure: tuple[grpc.StatusCode, str] | None = None
        try:
            while True:
                try:
                    item = await latest.take()
                    if item is None:
                        break
                    msg, t, dropped = item
                    obs_metrics.observe_dropped(dropped)
                    obs_logs.bind(session_id or msg.session_id or None, msg.seq)
                    if not session_id:
                        if not msg.session_id:
                            raise InvalidArgument(
                                "observation.session_id", "is required on a stream's first observation"
                            )
                        session_id = msg.session_id
                    elif msg.session_id and msg.session_id != session_id:
                        raise InvalidArgument(
                            "observation.session_id", "differs from the session this stream is bound to"
                        )
                    obs, images = self._intake(msg)
                    reply = await self.service.step(
                        session_id,
                        obs,
                        images=images,
                        received_at=t,
                        dropped=dropped,
                        deadline_at=_deadline_at(context, t),
                        session=record,
                    )
                    record = reply.record
                    out = chunk_to_proto(reply)
                except Exception as exc:
                    failure = status_for(exc, "Session")
                    break
                yield out
        finally:
            reader.cancel()
        if failure is not None:
            await context.abort(*failure)

    async def EndSession(self, request: Any, context: Any) -> Any:
        obs_logs.bind(request.session_id or None)
        try:
            outcome = _OUTCOMES.get(request.outcome)
            if outcome is None:
                raise InvalidArgument("outcome", f"unknown Outcome value {request.outcome}")
            rec = await self.service.end_session(request.session_id, outcome)
            return steering_pb2.EndSessionResponse(
                session_id=rec.session_id,
                steps=rec.steps,
                fallbacks=rec.fallbacks,
                dropped_observations=rec.dropped,
                flagged=rec.flagged,
            )
        except Exception as exc:
            code, details = status_for(exc, "EndSession")
        await context.abort(code, details)
