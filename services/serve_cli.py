"""``robocritic serve``: the orchestrator gRPC API and the REST critic over the configured models, until
SIGTERM/SIGINT (then in-flight steps drain, recordings flush, the models stop).

Prints one line ``robocritic serve: ready grpc=HOST:PORT http=HOST:PORT`` on stdout once it accepts
calls (what scripts wait for). See docs/serving.md for the two modes.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=("embedded", "ray", "join"), default="ray",
                   help="ray (default): a local Ray Serve application for the models; embedded: the models "
                        "in this process, no Ray (what the demo uses on small machines); join: the orchestrator "
                        "of a Ray cluster whose Serve app is already deployed (KubeRay, compose), never (re)deploying it")
    p.add_argument("--grpc-port", type=int, default=None, help="orchestrator port (settings orchestrator.grpc_port)")
    p.add_argument("--http-port", type=int, default=None, help="REST port (settings http.port)")
    p.add_argument("--ray-cpus", type=int, default=None, help="CPUs for the local Ray cluster (ray mode)")
    p.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads (embedded mode)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--log-format", choices=("json", "text"), default="json",
                   help="orchestrator log lines: JSON with session id and step seq (default), or text")


def _with_ports(settings: Any, args: argparse.Namespace) -> Any:
    changes: dict[str, Any] = {}
    if args.grpc_port is not None:
        changes["orchestrator"] = settings.orchestrator.model_copy(update={"grpc_port": args.grpc_port})
    if args.http_port is not None:
        changes["http"] = settings.http.model_copy(update={"port": args.http_port})
    return settings.model_copy(update=changes) if changes else settings


def run(args: argparse.Namespace, settings: Any) -> int:
    from services.observability.logs import configure_logging

    configure_logging(args.log_level, args.log_format)
    for port_name in ("grpc_port", "http_port"):
        v = getattr(args, port_name)
        if v is not None and not 0 <= v <= 65535:
            print(f"robocritic serve: --{port_name.replace('_', '-')} must be in [0, 65535], got {v}", file=sys.stderr)
            return 2
    settings = _with_ports(settings, args)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)
    from services.stack import Stack, serve_forever

    try:
        if args.mode == "ray":
            os.environ.setdefault("RAY_AUTH_MODE", "disabled")
            from services.stack import ray_steerer

            stack = Stack(settings, "ray", steerer=ray_steerer(settings, num_cpus=args.ray_cpus))
        elif args.mode == "join":
            os.environ.setdefault("RAY_AUTH_MODE", "disabled")
            from services.serve_join import join_steerer

            # The app belongs to the cluster: this process only orchestrates (and never shuts Serve down).
            stack = Stack(settings, "join", steerer=join_steerer(settings), rest=False)
        else:
            stack = Stack(settings, "embedded")
            stack.load()
    except (OSError, ValueError) as exc:
        print(f"robocritic serve: cannot load the models: {exc}", file=sys.stderr)
        return 2

    return serve_forever(stack, "robocritic serve")
