"""What keeps a serving process from starting, checked before any model loads (``services/serving.py``
prints the line and exits: 2 for a configuration, 1 for a taken port), instead of a traceback minutes later
or a process that dies after its gRPC port came up."""

from __future__ import annotations

import os

from services.common.net import port_taken, unprotected
from services.common.settings import Settings
from services.orchestrator.trigger import TriggerModel


def serves_rest(mode: str) -> bool:
    """Whether this process opens the REST port: embedded (uvicorn) and ray (Serve's proxy); a joined
    cluster's REST is the cluster's."""
    return mode in ("embedded", "ray")


def startup_problem(settings: Settings, mode: str) -> str | None:
    """What in ``settings`` keeps this process from starting, as the one line to print (None: nothing):
    TLS half-configured or unreadable, a non-loopback port without a token (unless ``insecure``), a
    trigger model (``steering.skip_model``) that does not load."""
    orch, http = settings.orchestrator, settings.http
    if settings.steering.skip_model:
        try:
            TriggerModel.load(settings.steering.skip_model)
        except ValueError as exc:
            return str(exc)
    if bool(orch.tls_cert) != bool(orch.tls_key):
        missing = "orchestrator.tls_key" if orch.tls_cert else "orchestrator.tls_cert"
        return f"{missing}: TLS needs both tls_cert and tls_key"
    for name in ("tls_cert", "tls_key"):
        path = getattr(orch, name)
        if path and not os.access(path, os.R_OK):
            return f"orchestrator.{name}: cannot read {path!r}"
    problem = unprotected("orchestrator", orch.host, orch.auth_token, orch.insecure)
    if problem is None and serves_rest(mode):
        problem = unprotected("http", http.host, http.auth_token, http.insecure)
    return problem


def taken_port(settings: Settings, mode: str) -> str | None:
    """The first port this process will listen on that another one holds, as the line to print."""
    orch, http = settings.orchestrator, settings.http
    ports = [("orchestrator.grpc_port", orch.host, orch.grpc_port)]
    if serves_rest(mode):
        ports.append(("http.port", http.host, http.port))
    for name, host, port in ports:
        if port_taken(host, port):
            return f"{name}: {host}:{port} is already in use"
    return None
