"""The thin robot client: grpcio + numpy + the generated stubs + the codec, nothing else.

    client = RobotClient("orchestrator:50051", token=os.environ["ROBOCRITIC_TOKEN"])
    client.open_session(task="push the puck", num_samples=100, num_candidates=5, deadline_s=2.0)
    chunk = client.step(obs, timeout=3.0)              # one observation -> one ActionChunk
    with client.stream() as s:                          # or: stream observations, receive chunks
        s.send(obs); chunk = s.recv(timeout=3.0)
    client.end_session("success")                       # labels the recorded episode

Every call carries a deadline. UNAVAILABLE (server restarting or draining, link down) is retried with
exponential backoff and full jitter within that call's deadline; other errors are raised as the
``grpc.RpcError`` the server sent (``e.code()``, ``e.details()`` naming the offending field). The client
numbers observations itself (``seq`` 0, 1, 2, ...; a retried step keeps its number).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import grpc
import numpy as np

from services.common import codec
from services.common.pb.robocritic.v1 import observation_pb2, steering_pb2, steering_pb2_grpc
from services.common.types import Observation
from services.orchestrator.retry import Backoff

_OUTCOMES = {
    None: steering_pb2.OUTCOME_UNKNOWN,
    "unknown": steering_pb2.OUTCOME_UNKNOWN,
    "success": steering_pb2.OUTCOME_SUCCESS,
    "failure": steering_pb2.OUTCOME_FAILURE,
}
# The session options are the wire message's fields (the server's SessionOptions mirrors them).
_OPTION_FIELDS = tuple(f.name for f in steering_pb2.SessionOptions.DESCRIPTOR.fields)


@dataclass(frozen=True)
class Chunk:
    """One ActionChunk, decoded. ``actions[:execute_steps]`` is what the robot should execute."""

    seq: int
    actions: np.ndarray  # float32 [H, D]
    execute_steps: int
    chosen_index: int  # -1: base-policy sample (fallback, or steering off)
    fallback: bool
    fallback_reason: str
    fallback_detail: str
    dropped_observations: int
    timings_ms: dict[str, float]
    candidate_indices: list[int] = field(default_factory=list)
    votes: list[float] = field(default_factory=list)
    pairwise: np.ndarray | None = None  # float32 [K, K] (a partial step's: over ``arrived``)
    selection: str = ""  # "skipped", "partial" or "" (the full tournament, or a fallback)
    fps_spread: float = 0.0
    arrived: list[int] = field(default_factory=list)  # partial: the positions voted on
    switch_margin: float = 0.0
    kept_base: bool = False
    seam_distances: list[float] = field(default_factory=list)
    # Pipelined steering (session option speculate): "hit", "miss", "none" ("" when off), why, and the
    # distance of this observation's state to the predicted one; timings_ms["speculation_saved"] on a hit.
    speculation: str = ""
    speculation_reason: str = ""
    speculation_state_distance: float = 0.0

    @classmethod
    def from_proto(cls, msg: steering_pb2.ActionChunk) -> Chunk:
        t = msg.timings
        d = msg.diagnostics
        return cls(
            seq=msg.seq,
            actions=codec.tensor_from_proto(msg.actions, "actions", max_bytes=1 << 30),
            execute_steps=msg.execute_steps,
            chosen_index=msg.chosen_index,
            fallback=msg.fallback,
            fallback_reason=msg.fallback_reason,
            fallback_detail=msg.fallback_detail,
            dropped_observations=msg.dropped_observations,
            timings_ms={
                "policy": t.policy_ms,
                "fps": t.fps_ms,
                "world_model": t.world_model_ms,
                "critic": t.critic_ms,
                "total": t.total_ms,
                "queue": t.queue_ms,
                "pace": t.pace_ms,
                "speculation_saved": t.speculation_saved_ms,
            },
            candidate_indices=list(d.candidate_indices),
            votes=list(d.votes),
            pairwise=codec.tensor_from_proto(d.pairwise, "pairwise") if d.HasField("pairwise") else None,
            selection=msg.selection,
            fps_spread=d.fps_spread,
            arrived=list(d.arrived),
            switch_margin=d.switch_margin,
            kept_base=d.kept_base,
            seam_distances=list(d.seam_distances),
            speculation=msg.speculation,
            speculation_reason=msg.speculation_reason,
            speculation_state_distance=d.speculation_state_distance,
        )


@dataclass(frozen=True)
class SessionInfo:
    session_id: str
    options: dict[str, Any]  # the effective options (after the server's defaults and clamping)
    limits: steering_pb2.SessionLimits
    action_horizon: int
    action_dim: int
    cameras: tuple[str, ...] = ()  # the views of the frames the critic judges (OpenSessionResponse.cameras)
    inputs: steering_pb2.ModelInputs | None = None  # what the session's models read (cameras, state, extras)


class ClientCore:
    """What ``RobotClient`` and ``AsyncRobotClient`` share: the channel (its kind is the subclass's:
    ``_secure_channel`` / ``_insecure_channel``), the token, the retry rule's decisions, the open session
    and the observation numbering."""

    _secure_channel: Any = staticmethod(grpc.secure_channel)
    _insecure_channel: Any = staticmethod(grpc.insecure_channel)

    def __init__(
        self,
        target: str,
        token: str | None = None,
        tls_root_cert: bytes | str | None = None,
        *,
        timeout: float = 30.0,
        image_encoding: str = "png",
        client_name: str = "robocritic-robot-client",
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 2.0,
        min_attempt_s: float = 0.1,
        tls_server_name: str | None = None,
        channel_options: list[tuple[str, Any]] | None = None,
    ) -> None:
        self.target, self.timeout, self.image_encoding, self.client_name = (
            target,
            timeout,
            image_encoding,
            client_name,
        )
        self.backoff_initial_s, self.backoff_max_s, self.min_attempt_s = (
            backoff_initial_s,
            backoff_max_s,
            min_attempt_s,
        )
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        opts = make_channel_options(channel_options, tls_server_name)
        if tls_root_cert is not None:
            root = tls_root_cert.encode() if isinstance(tls_root_cert, str) else tls_root_cert
            self._channel = self._secure_channel(
                target, grpc.ssl_channel_credentials(root_certificates=root), opts
            )
        else:
            self._channel = self._insecure_channel(target, opts)
        self._stub = steering_pb2_grpc.SteeringServiceStub(self._channel)
        self.session: SessionInfo | None = None
        self._seq = 0

    # ------------------------------------------------------------------------------------ plumbing

    def _backoff(self, timeout: float | None) -> Backoff:
        return Backoff(
            self.timeout if timeout is None else timeout,
            self.backoff_initial_s,
            self.backoff_max_s,
            self.min_attempt_s,
        )

    @staticmethod
    def _pause_after(exc: Any, unavailable: Any, retry: Backoff) -> float:
        """The pause before retrying after ``exc`` (an ``RpcError``; ``unavailable``: the last UNAVAILABLE
        before it, or None); raises what the caller should see instead: any other code, or, once the time
        is up, the UNAVAILABLE that caused the retries rather than the retry's own deadline."""
        if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED and unavailable is not None:
            raise unavailable from None
        if exc.code() != grpc.StatusCode.UNAVAILABLE:
            raise exc
        pause = retry.pause()
        if pause is None:
            raise exc  # too little time left for a useful attempt: report the UNAVAILABLE itself
        return pause

    def _session_id(self) -> str:
        if self.session is None:
            raise RuntimeError("no open session: call open_session() first")
        return self.session.session_id

    def encode(self, obs: Observation, seq: int | None = None) -> observation_pb2.Observation:
        """The wire form of ``obs`` for the open session (validated locally: a CodecError names the field)."""
        if seq is None:
            seq, self._seq = self._seq, self._seq + 1
        obs = replace(obs, session_id=self._session_id(), seq=seq, timestamp=obs.timestamp or time.time())
        return codec.observation_to_proto(obs, image_encoding=self.image_encoding)

    def resume(self, session_id: str, next_seq: int = 0) -> None:
        """Continue an existing session (e.g. after this process restarted)."""
        self.session = SessionInfo(session_id, {}, steering_pb2.SessionLimits(), 0, 0)
        self._seq = next_seq


class RobotClient(ClientCore):
    def _call(self, fn: Any, request: Any, timeout: float | None) -> Any:
        """One RPC with a deadline; UNAVAILABLE retried with exponential backoff + full jitter until then.
        A retry that runs out of time reports the UNAVAILABLE that caused it, not its own deadline."""
        retry, unavailable = self._backoff(timeout), None
        while True:
            try:
                return fn(request, timeout=retry.left(), metadata=self._metadata)
            except grpc.RpcError as exc:
                pause = self._pause_after(exc, unavailable, retry)
                unavailable = exc
                time.sleep(pause)

    # ------------------------------------------------------------------------------------- the API

    def open_session(
        self, *, timeout: float | None = None, sends: dict[str, Any] | None = None, **options: Any
    ) -> SessionInfo:
        """``sends``: what this robot puts in every observation, ``{"cameras": [...], "extras": [...]}``;
        the server then refuses (FAILED_PRECONDITION naming the field) a session its models cannot serve
        from that, instead of every step falling back."""
        req = open_request(self.client_name, sends, options)
        self.session = session_info(self._call(self._stub.OpenSession, req, timeout))
        self._seq = 0
        return self.session

    def step(self, obs: Observation, timeout: float | None = None) -> Chunk:
        return Chunk.from_proto(self._call(self._stub.Step, self.encode(obs), timeout))

    def end_session(self, outcome: str | None = None, timeout: float | None = None) -> dict[str, int]:
        resp = self._call(self._stub.EndSession, end_request(self._session_id(), outcome), timeout)
        self.session = None
        return end_totals(resp)

    @contextmanager
    def stream(self, timeout: float = 3600.0) -> Iterator[ChunkStream]:
        """A bidirectional Session stream (deadline ``timeout`` for the whole stream). Not retried: on an
        error ``recv`` raises it and the caller opens a new stream (the session continues)."""
        s = ChunkStream(self, timeout)
        try:
            yield s
        finally:
            s.close()

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> RobotClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


_EOF = object()


class ChunkStream:
    """``send(obs)`` never blocks (the server plans on the newest and drops stale ones); ``recv`` returns
    the next chunk, raising the stream's ``grpc.RpcError`` if it failed."""

    def __init__(self, client: RobotClient, timeout: float) -> None:
        self._client = client
        self._out: queue.Queue[Any] = queue.Queue()
        self._in: queue.Queue[Any] = queue.Queue()
        self._call = client._stub.Session(self._requests(), timeout=timeout, metadata=client._metadata)
        self._reader = threading.Thread(target=self._read, name="robocritic-stream", daemon=True)
        self._reader.start()

    def _requests(self) -> Iterator[observation_pb2.Observation]:
        while True:
            item = self._out.get()
            if item is _EOF:
                return
            yield item

    def _read(self) -> None:
        try:
            for msg in self._call:
                self._in.put(Chunk.from_proto(msg))
            self._in.put(_EOF)
        except grpc.RpcError as exc:
            self._in.put(exc)

    def send(self, obs: Observation) -> int:
        """Queue an observation; returns its seq."""
        msg = self._client.encode(obs)
        self._out.put(msg)
        return msg.seq

    def recv(self, timeout: float | None = None) -> Chunk | None:
        """The next chunk; None once the server has closed the stream. Raises ``queue.Empty`` on timeout."""
        item = self._in.get(timeout=timeout)
        if isinstance(item, grpc.RpcError):
            self._in.put(item)  # keep raising it
            raise item
        if item is _EOF:
            self._in.put(item)
            return None
        return item

    def done_sending(self) -> None:
        self._out.put(_EOF)

    def close(self) -> None:
        self._out.put(_EOF)
        self._call.cancel()
        self._reader.join(timeout=5)


# ------------------------------------------------------------- what the sync and asyncio clients share


def open_request(
    client_name: str, sends: dict[str, Any] | None, options: dict[str, Any]
) -> steering_pb2.OpenSessionRequest:
    """The OpenSession request; unknown options or ``sends`` keys are a TypeError here, before the wire."""
    unknown = set(options) - set(_OPTION_FIELDS)
    if unknown:
        raise TypeError(f"unknown session option(s) {sorted(unknown)}; known: {_OPTION_FIELDS}")
    msg = steering_pb2.SessionOptions(**{k: v for k, v in options.items() if v is not None})
    req = steering_pb2.OpenSessionRequest(options=msg, client_name=client_name)
    if sends is not None:
        bad = set(sends) - {"cameras", "extras"}
        if bad:
            raise TypeError(f"sends: unknown key(s) {sorted(bad)}; known: cameras, extras")
        req.sends.CopyFrom(
            steering_pb2.RobotSends(
                cameras=list(sends.get("cameras", ())), extras=list(sends.get("extras", ()))
            )
        )
    return req


def session_info(resp: steering_pb2.OpenSessionResponse) -> SessionInfo:
    eff = resp.effective_options
    return SessionInfo(
        session_id=resp.session_id,
        options={k: getattr(eff, k) for k in _OPTION_FIELDS},
        limits=resp.limits,
        action_horizon=resp.action_horizon,
        action_dim=resp.action_dim,
        cameras=tuple(resp.cameras),
        inputs=resp.inputs,
    )


def end_request(session_id: str, outcome: str | None) -> steering_pb2.EndSessionRequest:
    if outcome not in _OUTCOMES:
        raise ValueError(f"outcome must be 'success', 'failure', 'unknown' or None, got {outcome!r}")
    return steering_pb2.EndSessionRequest(session_id=session_id, outcome=_OUTCOMES[outcome])


def end_totals(resp: steering_pb2.EndSessionResponse) -> dict[str, int]:
    return {
        "steps": resp.steps,
        "fallbacks": resp.fallbacks,
        "dropped_observations": resp.dropped_observations,
        "flagged": resp.flagged,
    }


def make_channel_options(
    extra: list[tuple[str, Any]] | None, tls_server_name: str | None
) -> list[tuple[str, Any]]:
    """Message sizes, keepalives, and a quick reconnect after a server restart (the channel's own backoff
    would otherwise grow to 2 min)."""
    opts = [
        ("grpc.max_receive_message_length", 64 << 20),
        ("grpc.max_send_message_length", 64 << 20),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 2_000),
        *(extra or []),
    ]
    if tls_server_name:
        opts.append(("grpc.ssl_target_name_override", tls_server_name))
    return opts
