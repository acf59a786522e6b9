"""How a robocritic process starts: ``robocritic serve`` (and its alias ``python -m services.serve_join``).

The orchestrator's gRPC server over the three models, and the REST critic, in one of three modes, with
the same orchestrator code and one signal/drain loop:

* ``embedded``: the models are loaded in this process (each on its own worker thread inside the steering
  core) and the REST critic is served by uvicorn beside the gRPC server. No Ray: what the demo and a
  laptop use.
* ``ray``: a local Ray cluster runs the Serve application of ``services.app.build_app`` (deployments with
  batching and replicas, REST on Serve's HTTP proxy); this process is the orchestrator over
  DeploymentHandles. It deploys the app, and shuts Serve down when it stops.
* ``join``: the orchestrator of a cluster whose Serve app the cluster itself deployed (KubeRay's
  RayService, the compose Ray head): it connects to ``RAY_ADDRESS`` (default ``auto``), waits until the
  app is RUNNING, and never (re)deploys it or shuts Serve down, since an orchestrator that did would fight
  the operator, or take the models down for every other orchestrator replica. REST is the cluster's.

``services.steerers.load_steerer(settings, mode)`` builds the steering core once per mode (blocking: call it outside the
event loop); ``Stack`` starts and stops the servers around it (drain in-flight steps, then REST, then the
models); ``serve(stack, prog)`` runs it until SIGTERM/SIGINT and prints the ready line scripts wait for
(``robocritic serve: ready grpc=HOST:PORT http=HOST:PORT``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from services.common.capabilities import Closeable
from services.common.net import bind_socket
from services.common.settings import Settings
from services.orchestrator.server import OrchestratorServer, build_server
from services.orchestrator.steerer import Steerer
from services.startup import startup_problem, taken_port
from services.steerers import MODES, load_steerer

log = logging.getLogger(__name__)

CLOSE_WAIT_S = 2.0  # for each embedded model's close() after the drain
REST_STOP_S = 3.0  # for uvicorn to close its connections
EXIT_WAIT_S = 1.0  # after the loop: for worker threads before a stuck one is abandoned
SIGNALS = (signal.SIGTERM, signal.SIGINT)

# --------------------------------------------------------------------------------------- the stack


def _rest_server(settings: Settings, critic: Any) -> Any:
    """uvicorn around the REST app (``serve(sockets=[...])`` on a socket bound beforehand)."""
    import uvicorn

    from services.rest_app import create_rest_app

    class RestServer(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):  # type: ignore[no-untyped-def]  # the stack owns SIGTERM/SIGINT
            yield

    app = create_rest_app(critic, settings)
    return RestServer(
        uvicorn.Config(
            app,
            host=settings.http.host,
            port=settings.http.port,
            log_level="warning",
            lifespan="on",
            access_log=False,
        )
    )


class Stack:
    """The gRPC orchestrator over ``steerer`` (loaded for ``mode`` by ``load()`` when not given) and, in
    embedded mode with ``rest``, the REST critic. ``start()`` / ``stop()`` are what ``serve`` calls
    around its signal wait; tests drive them directly."""

    def __init__(
        self,
        settings: Settings,
        mode: str = "embedded",
        *,
        steerer: Steerer | None = None,
        rest: bool = True,
        rest_socket: Any = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.settings, self.mode = settings, mode
        self.rest_enabled = rest and mode == "embedded"  # ray: Serve's proxy serves REST; join: the cluster's
        self._steerer = steerer
        self.grpc: OrchestratorServer | None = None
        self._rest: Any = None
        self._rest_task: asyncio.Task[None] | None = None
        self._rest_socket = rest_socket  # bound by the caller before the models load, or by start()

    def load(self) -> Steerer:
        """Load the models (blocking; call before the event loop in ``ray`` mode)."""
        if self._steerer is None:
            self._steerer = load_steerer(self.settings, self.mode)
        return self._steerer

    @property
    def grpc_port(self) -> int:
        if self.grpc is None:
            raise RuntimeError("stack not started")
        return self.grpc.port

    async def start(self) -> None:
        """REST's port is bound first, so a taken one fails before gRPC serves anything; then gRPC."""
        steerer = self._steerer if self._steerer is not None else await asyncio.to_thread(self.load)
        s = self.settings
        if self.rest_enabled and self._rest_socket is None:
            try:
                self._rest_socket = bind_socket(s.http.host, s.http.port)
            except OSError as exc:
                raise OSError(
                    f"http.port: cannot bind {s.http.host}:{s.http.port} ({exc.strerror})"
                ) from None
        self.grpc = build_server(s, steerer=steerer)
        await self.grpc.start()
        if self.rest_enabled:
            self._rest = _rest_server(s, steerer.critic)
            self._rest_task = asyncio.create_task(self._rest.serve(sockets=[self._rest_socket]))
            while not self._rest.started:
                if self._rest_task.done():
                    raise OSError(f"REST server on port {s.http.port} did not start")
                await asyncio.sleep(0.02)
        log.info(
            "robocritic stack (%s) up: gRPC on %s:%d, REST on %s:%d",
            self.mode,
            s.orchestrator.host,
            self.grpc.port,
            s.http.host,
            self.http_port,
        )

    @property
    def http_port(self) -> int:
        """The REST port (the bound one when ``http.port`` is 0)."""
        if self._rest_socket is not None:
            return int(self._rest_socket.getsockname()[1])
        return int(self.settings.http.port)

    async def stop(self, grace_s: float | None = None) -> None:
        if self.grpc is not None:
            await self.grpc.drain(grace_s)
        if self._steerer is not None:
            self._steerer.close()
            for model in (self._steerer.policy, self._steerer.worldmodel, self._steerer.critic):
                if self.mode == "embedded" and isinstance(model, Closeable):
                    # on a daemon thread: a hung model must not hold the process past its drain
                    closing = threading.Thread(target=_quietly, args=(model.close,), daemon=True)
                    closing.start()
                    await asyncio.to_thread(closing.join, CLOSE_WAIT_S)
        if self._rest is not None and self._rest_task is not None:
            self._rest.should_exit = True
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._rest_task, REST_STOP_S)
        if self.mode == "ray":  # this process deployed the app; in join mode it belongs to the cluster
            with contextlib.suppress(Exception):
                from ray import serve

                await asyncio.to_thread(serve.shutdown)


# ------------------------------------------------------------------------------- the serving loop


async def _until_signal(stack: Stack, on_ready: Callable[[Stack], None]) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in SIGNALS:
        loop.add_signal_handler(sig, stop.set)
    try:
        await stack.start()
        on_ready(stack)
        await stop.wait()
        log.info("signal received: draining")
    finally:
        for sig in SIGNALS:
            loop.remove_signal_handler(sig)
        await stack.stop()


def serve(stack: Stack, prog: str) -> int:
    """Run ``stack`` until SIGTERM or SIGINT, then drain and stop in order. Prints the ready line once it
    accepts calls. 1 with a message when a port cannot be bound, 2 when the models do not fit together
    (the critic refused the world model's camera at start-up)."""
    settings = stack.settings

    def ready(s: Stack) -> None:
        print(
            f"robocritic serve: ready grpc={settings.orchestrator.host}:{s.grpc_port} "
            f"http={settings.http.host}:{s.http_port}",
            flush=True,
        )

    try:
        asyncio.run(_until_signal(stack, ready))
    except OSError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return _exit(1)
    except ValueError as exc:
        print(f"{prog}: cannot load the models: {exc}", file=sys.stderr)
        return _exit(2)
    return _exit(0)


def _quietly(fn: Callable[[], Any]) -> None:
    with contextlib.suppress(Exception):
        fn()


def _exit(code: int) -> int:
    """``code``, or, when a model's worker thread is still stuck in a call (a hung sync model, which the
    interpreter would wait for at exit, forever), exit now: the drain has answered or refused every step."""
    stuck = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    deadline = time.monotonic() + EXIT_WAIT_S
    for t in stuck:
        t.join(max(0.0, deadline - time.monotonic()))
    busy = [t.name for t in stuck if t.is_alive()]
    if not busy:
        return code
    log.warning("exiting with threads still busy (a model call that does not return): %s", ", ".join(busy))
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


# ------------------------------------------------------------------------------ robocritic serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=MODES,
        default="ray",
        help="ray (default): a local Ray Serve application for the models; embedded: the models "
        "in this process, no Ray (what the demo uses on small machines); join: the orchestrator "
        "of a Ray cluster whose Serve app is already deployed (KubeRay, compose), never (re)deploying it",
    )
    p.add_argument(
        "--grpc-port", type=int, default=None, help="orchestrator port (settings orchestrator.grpc_port)"
    )
    p.add_argument("--http-port", type=int, default=None, help="REST port (settings http.port)")
    p.add_argument("--ray-cpus", type=int, default=None, help="CPUs for the local Ray cluster (ray mode)")
    p.add_argument(
        "--app-name", default=None, help="join mode: the Serve application to join (default: robocritic)"
    )
    p.add_argument(
        "--wait-s", type=float, default=600.0, help="join mode: how long to wait for the app to be RUNNING"
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="serve a non-loopback host without a token (orchestrator.insecure, http.insecure); "
        "without it that configuration refuses to start",
    )
    p.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads (embedded mode)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument(
        "--log-format",
        choices=("json", "text"),
        default="json",
        help="orchestrator log lines: JSON with session id and step seq (default), or text",
    )


def _with_ports(settings: Settings, args: argparse.Namespace) -> Settings:
    changes: dict[str, Any] = {}
    if args.grpc_port is not None:
        changes["orchestrator"] = settings.orchestrator.model_copy(update={"grpc_port": args.grpc_port})
    if args.http_port is not None:
        changes["http"] = settings.http.model_copy(update={"port": args.http_port})
    if getattr(args, "insecure", False):
        changes["orchestrator"] = changes.get("orchestrator", settings.orchestrator).model_copy(
            update={"insecure": True}
        )
        changes["http"] = changes.get("http", settings.http).model_copy(update={"insecure": True})
    return settings.model_copy(update=changes) if changes else settings


def run(args: argparse.Namespace, settings: Settings) -> int:
    from services.observability.logs import configure_logging

    prog = "robocritic serve"
    configure_logging(args.log_level, args.log_format)
    for port_name in ("grpc_port", "http_port"):
        v = getattr(args, port_name)
        if v is not None and not 0 <= v <= 65535:
            print(f"{prog}: --{port_name.replace('_', '-')} must be in [0, 65535], got {v}", file=sys.stderr)
            return 2
    if not args.wait_s > 0:
        print(f"{prog}: --wait-s must be > 0, got {args.wait_s}", file=sys.stderr)
        return 2
    settings = _with_ports(settings, args)
    problem = startup_problem(settings, args.mode)
    if not problem:
        from services.worldmodel.factory import with_steering_defaults

        try:
            settings, own = with_steering_defaults(settings)
        except (OSError, ValueError) as exc:
            problem = f"worldmodel.path: {exc}"
        else:
            if own:  # the learned world model's steer_samples, unless the settings give num_samples
                print(f"{prog}: steering {own} (the world model's steer_samples)", file=sys.stderr)
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return 2
    taken = taken_port(settings, args.mode)
    if taken:  # before minutes of model loading, not after
        print(f"{prog}: {taken}", file=sys.stderr)
        return 1
    rest_socket = None
    if args.mode == "embedded":
        try:
            rest_socket = bind_socket(settings.http.host, settings.http.port)
        except OSError as exc:
            print(
                f"{prog}: http.port: cannot bind {settings.http.host}:{settings.http.port} ({exc.strerror})",
                file=sys.stderr,
            )
            return 1
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.mode != "embedded":
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)
    try:
        steerer = load_steerer(
            settings, args.mode, ray_cpus=args.ray_cpus, app_name=args.app_name, wait_s=args.wait_s
        )
    except (TimeoutError, ConnectionError, RuntimeError) as exc:
        if args.mode == "join":  # the cluster, or its app, is not there (yet): the operator retries
            print(f"{prog}: {exc}", file=sys.stderr)
            return 1
        if isinstance(exc, RuntimeError):
            raise
        print(f"{prog}: cannot load the models: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"{prog}: cannot load the models: {exc}", file=sys.stderr)
        return 2
    return serve(Stack(settings, args.mode, steerer=steerer, rest_socket=rest_socket), prog)
