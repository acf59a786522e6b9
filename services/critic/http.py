"""The REST critic: a thin FastAPI router over :class:`services.critic.http_logic.CriticService`.

``POST /v1/critic/compare``, ``POST /v1/critic/rank``, ``GET /v1/critic/limits``, ``GET /healthz``
(liveness), ``GET /readyz`` (the critic answers), ``GET /metrics`` (Prometheus, open like the probes),
``GET /viewer`` (the episode viewer, when ``orchestrator.record_dir`` is set), OpenAPI at ``/openapi.json``
and ``/docs``.

* Auth: when ``http.auth_token`` is set, ``/v1/*`` needs ``Authorization: Bearer <token>`` (401 otherwise,
  compared in constant time); health probes and the schema stay open.
* Bad input: 422 with FastAPI's ``{"detail": [{"loc": [...], "msg": ..., "type": ...}]}``; request
  values are never echoed back (an image payload can be megabytes).
* Body size: 413 when ``Content-Length`` exceeds ``http.max_body_bytes`` and, for bodies without
  one (chunked) or with a lying one, when the bytes actually received do.

``create_rest_app(critic, settings)`` builds the whole app, so the same router runs under Ray Serve's
ingress (``services/app.py``), embedded with uvicorn, and in tests with a fake critic.
"""

from __future__ import annotations

import hmac
import json
from collections.abc import Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.critic.http_logic import CriticFailure, CriticService, FieldError
from services.critic.http_schemas import (
    CompareRequest,
    CompareResponse,
    Limits,
    RankRequest,
    RankResponse,
    Status,
)

_bearer = HTTPBearer(auto_error=False, description="required when the server sets http.auth_token")


def _service(request: Request) -> CriticService:
    return request.app.state.critic_service


def _authorize(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    token: str = request.app.state.auth_token
    if not token:
        return
    given = creds.credentials if creds is not None and creds.scheme.lower() == "bearer" else ""
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(401, "missing or invalid bearer token", headers={"WWW-Authenticate": "Bearer"})


def _problems(exc: FieldError | CriticFailure) -> Exception:
    """FieldError -> 422 naming the field (FastAPI's format); CriticFailure -> 503 (retry) / 500."""
    if isinstance(exc, FieldError):
        return RequestValidationError([{"type": "value_error", "loc": exc.loc, "msg": exc.msg}])
    return HTTPException(503 if exc.retryable else 500, str(exc))


router = APIRouter()
v1 = APIRouter(prefix="/v1/critic", tags=["critic"], dependencies=[Depends(_authorize)])


@v1.post("/compare", response_model=CompareResponse, summary="Is image b further along the task than a?")
async def compare(req: CompareRequest, svc: CriticService = Depends(_service)) -> CompareResponse:
    try:
        return await svc.compare(req)
    except (FieldError, CriticFailure) as exc:
        raise _problems(exc) from None


@v1.post("/rank", response_model=RankResponse, summary="All pairs of K images: votes, matrix, winner")
async def rank(req: RankRequest, svc: CriticService = Depends(_service)) -> RankResponse:
    try:
        return await svc.rank(req)
    except (FieldError, CriticFailure) as exc:
        raise _problems(exc) from None


@v1.get("/limits", response_model=Limits, summary="What this server accepts")
async def limits(svc: CriticService = Depends(_service)) -> Limits:
    return svc.limits


@router.get("/healthz", response_model=Status, tags=["health"])
async def healthz() -> Status:
    return Status(status="ok")


@router.get("/readyz", response_model=Status, tags=["health"], responses={503: {"model": Status}})
async def readyz(svc: CriticService = Depends(_service)) -> Any:
    if await svc.ready():
        return Status(status="ready")
    return JSONResponse({"status": "not ready"}, status_code=503)


router.include_router(v1)


@router.get("/metrics", tags=["health"], response_class=Response, summary="Prometheus metrics (this process)")
async def prometheus_metrics() -> Response:
    from services.observability.metrics import render

    body, content_type = render()
    return Response(body, media_type=content_type)


async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
    # FastAPI's own handler echoes each bad value ("input"); keep the path, message and type only.
    detail = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
              for e in exc.errors()]
    return JSONResponse({"detail": detail}, status_code=422)


class BodyLimitMiddleware:
    """413 for request bodies over ``max_bytes``: by ``Content-Length`` before the app runs, and by
    counting the bytes received (chunked bodies, or a Content-Length that undercounts)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, int(max_bytes)

    async def _too_large(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body is over the limit of {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared < 0 or declared > self.max_bytes:
                    if declared < 0:
                        await send({"type": "http.response.start", "status": 400, "headers": []})
                        await send({"type": "http.response.body", "body": b"bad Content-Length"})
                    else:
                        await self._too_large(send)
                    return
        received, over, started = 0, False, False

        async def counting_receive() -> Message:
            nonlocal received, over
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    over = True
                    return {"type": "http.disconnect"}  # the app stops reading; we answer 413 below
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if over:
                return  # whatever the app says about the cut-off body is replaced by the 413
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not over:
                raise
        if over and not started:
            await self._too_large(send)


def create_rest_app(
    critic: Any, settings: Any, *, ready: Callable[[], Awaitable[bool]] | None = None, title: str = "robocritic"
) -> FastAPI:
    """The REST app over ``critic`` (sync or async; ``compare_set`` used when present). ``settings`` is
    the ``Settings`` object (its ``critic`` limits and ``http`` section); ``ready`` an optional async probe
    for ``/readyz`` (default: ready when a critic is given)."""
    service = CriticService.from_settings(critic, settings, ready=ready)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        service.close()

    app = FastAPI(title=title, version="1", lifespan=lifespan,
                  description="Pairwise task-progress critic: which frame shows more progress?")
    app.state.critic_service = service
    app.state.auth_token = settings.http.auth_token
    app.include_router(router)
    record_dir = getattr(getattr(settings, "orchestrator", None), "record_dir", "")
    if record_dir:  # the episode viewer over the recordings (docs/observability.md); same auth as /v1
        from services.viewer.routes import viewer_router

        app.include_router(viewer_router(Path(record_dir) / "episodes", dependencies=[_authorize]))
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.http.max_body_bytes)
    return app
