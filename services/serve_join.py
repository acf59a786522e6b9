"""The orchestrator of a deployed Ray cluster: join it, wait for the Serve app, never (re)deploy it.

``robocritic serve --mode ray`` (``services.stack.ray_steerer``) *deploys* ``build_app(settings)`` with
``serve.run`` and shuts Serve down when it stops: right for a cluster of its own, wrong when the cluster
belongs to KubeRay's RayService (or a compose Ray head that deployed the app from its Serve config). There
the app is declared in the Serve config (``serveConfigV2``), and an orchestrator that redeploys it fights
the operator, and one that calls ``serve.shutdown`` on SIGTERM takes the models down for every other
orchestrator replica.

``python -m services.serve_join [--config FILE] [--set k=v]`` connects to ``RAY_ADDRESS`` (default
``auto``: a Ray node in this container/pod), waits until application ``robocritic`` is RUNNING, runs the
gRPC orchestrator over its DeploymentHandles, and on SIGTERM drains and exits without touching the app.
Prints the same ready line as ``robocritic serve``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger(__name__)

APP_RUNNING = "RUNNING"
APP_FAILED = ("DEPLOY_FAILED", "UNHEALTHY")


def wait_for_app(app_name: str, timeout_s: float, poll_s: float = 2.0,
                 status: Callable[[], Any] | None = None, sleep: Callable[[float], None] = time.sleep) -> None:
    """Until ``serve.status()`` reports ``app_name`` RUNNING. Raises TimeoutError (naming the last status
    seen) after ``timeout_s``, and RuntimeError at once when the app's deployment failed."""
    if status is None:
        from ray import serve

        status = serve.status
    deadline = time.monotonic() + timeout_s
    seen = "absent"
    while True:
        try:
            app = status().applications.get(app_name)
        except Exception as exc:  # the Serve controller is not up yet
            app, seen = None, f"serve not reachable ({type(exc).__name__})"
        if app is not None:
            seen = str(app.status)
            if seen == APP_RUNNING:
                return
            if seen in APP_FAILED:
                raise RuntimeError(f"serve application {app_name!r} is {seen}: {app.message[:300]}")
        if time.monotonic() + poll_s > deadline:
            raise TimeoutError(f"serve application {app_name!r} not RUNNING after {timeout_s:.0f} s (last: {seen})")
        sleep(poll_s)


def join_steerer(settings: Any, *, app_name: str | None = None, timeout_s: float = 600.0) -> Any:
    """Connect to the running cluster and return the steering core over the deployed app's handles."""
    from services.common.serve_env import apply_serve_env

    apply_serve_env(settings)  # the replicas get theirs from the app's runtime_env
    import ray

    from services.orchestrator.handles import APP_NAME, app_handles, frames_by_reference
    from services.orchestrator.steerer import Steerer, StepOptions

    name = app_name or APP_NAME
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS", "auto"), log_to_driver=False)
    wait_for_app(name, timeout_s)
    by_ref = frames_by_reference(settings.orchestrator.serve_frames, joined=True)
    return Steerer(*app_handles(name, frames_by_reference=by_ref), StepOptions.from_settings(settings.steering))


def main(argv: Sequence[str] | None = None) -> int:
    from services.common.settings import load_settings
    from services.stack import Stack, serve_forever

    p = argparse.ArgumentParser(prog="python -m services.serve_join", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML settings file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--app-name", default=None, help="Serve application to join (default: robocritic)")
    p.add_argument("--wait-s", type=float, default=600.0, help="how long to wait for the app to be RUNNING")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.wait_s > 0:
        print(f"serve_join: --wait-s must be > 0, got {args.wait_s}", file=sys.stderr)
        return 2
    try:
        settings = load_settings(args.config, args.overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"serve_join: bad settings: {exc}", file=sys.stderr)
        return 2
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    try:
        steerer = join_steerer(settings, app_name=args.app_name, timeout_s=args.wait_s)
    except (TimeoutError, RuntimeError, ConnectionError) as exc:
        print(f"serve_join: {exc}", file=sys.stderr)
        return 1
    # The app belongs to the cluster: this process only orchestrates, never shuts Serve down, and leaves
    # REST to the cluster's Serve proxy.
    return serve_forever(Stack(settings, "join", steerer=steerer, rest=False), "serve_join")


if __name__ == "__main__":
    sys.exit(main())
