"""Prometheus metrics of the orchestrator (``prometheus_client``), in one registry of their own.

Exposed as text by ``GET /metrics`` on the REST app (the same process as the orchestrator in embedded
mode) and, when ``orchestrator.metrics_port`` is set, on a port of the orchestrator process itself (what a
``ray``-mode or Kubernetes orchestrator pod is scraped on). The models' own serving metrics (the critic's
real batch sizes, its measured vision encodings) are Ray Serve metrics of ``CriticDeployment``, exported
by Ray's metrics agent.

=========================================== ========= ====================================================
name                                        type      labels / meaning
=========================================== ========= ====================================================
robocritic_step_stage_seconds               histogram ``stage``: policy, fps, world_model, critic (model
                                                      time inside the step), pace (an answer held,
                                                      steering.pace), plan (the steering core),
                                                      queue (waiting for a slot), total (receipt to reply)
robocritic_steps_total                      counter   ``result``: steered, fallback, base (steering off)
robocritic_fallbacks_total                  counter   ``reason``: world_model_deadline, world_model_shed, critic_error, ...
robocritic_selections_total                 counter   ``selection``: steered steps not from the full
                                                      tournament: skipped (adaptive trigger), reduced
                                                      (trigger_k), partial (anytime), kept_base
                                                      (conservative switch)
robocritic_speculation_total                counter   ``result``: pipelined steering's hit, miss, none
robocritic_speculation_saved_seconds        histogram a hit's plan time the robot did not wait for
robocritic_dropped_observations_total       counter   stale streamed observations skipped unplanned
robocritic_critic_pairs_per_step            histogram pairs one step asked the critic (C(K,2), x2 debias)
robocritic_critic_vision_encodings_per_step histogram images the critic encoded for one step: K for an
                                                      indexed critic (each frame once), 2 per pair else
robocritic_active_sessions                  gauge     live sessions in the session store (with Redis the
                                                      cluster-wide count: aggregate with max, not sum)
robocritic_sessions_opened_total            counter
robocritic_sessions_ended_total             counter   ``outcome``: success, failure, unknown
robocritic_rpc_errors_total                 counter   ``method``, ``code``: RPCs answered with an error
robocritic_policy_batch_size                histogram requests per batched policy call (embedded stack's
                                                      batch queue; Serve's deployment exports its own)
robocritic_critic_batch_size                histogram requests (steps) per batched critic call, likewise
=========================================== ========= ====================================================
"""

from __future__ import annotations

import logging
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    gc_collector,
    generate_latest,
    platform_collector,
    process_collector,
    start_http_server,
)

REGISTRY = CollectorRegistry(auto_describe=True)
process_collector.ProcessCollector(registry=REGISTRY)
platform_collector.PlatformCollector(registry=REGISTRY)
gc_collector.GCCollector(registry=REGISTRY)

STAGES = ("policy", "fps", "world_model", "critic", "plan", "queue", "total")
_SECONDS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 60.0)

STEP_SECONDS = Histogram(
    "robocritic_step_stage_seconds", "step latency by stage", ["stage"], buckets=_SECONDS, registry=REGISTRY
)
STEPS = Counter(
    "robocritic_steps", "planned steps by result (steered, fallback, base)", ["result"], registry=REGISTRY
)
FALLBACKS = Counter(
    "robocritic_fallbacks", "steps answered with the base sample, by reason", ["reason"], registry=REGISTRY
)
SELECTIONS = Counter(
    "robocritic_selections",
    "steered steps not chosen by the full tournament, by how",
    ["selection"],
    registry=REGISTRY,
)
SPECULATIONS = Counter(
    "robocritic_speculation",
    "steps of speculating sessions, by what their speculation did (hit, miss, none)",
    ["result"],
    registry=REGISTRY,
)
SPECULATION_SAVED = Histogram(
    "robocritic_speculation_saved_seconds",
    "speculation hits: how long the plan had run before the observation arrived",
    buckets=_SECONDS,
    registry=REGISTRY,
)
DROPPED = Counter(
    "robocritic_dropped_observations",
    "stale streamed observations dropped without planning",
    registry=REGISTRY,
)
CRITIC_PAIRS = Histogram(
    "robocritic_critic_pairs_per_step",
    "pairwise comparisons the critic answered per step",
    buckets=(1, 3, 6, 10, 15, 21, 28, 45, 66, 120, 256),
    registry=REGISTRY,
)
CRITIC_ENCODINGS = Histogram(
    "robocritic_critic_vision_encodings_per_step",
    "images the critic put through its vision encoder per step (K with frame reuse, 2 per pair without)",
    buckets=(1, 2, 3, 5, 8, 10, 16, 20, 32, 64, 128, 512),
    registry=REGISTRY,
)
ACTIVE_SESSIONS = Gauge("robocritic_active_sessions", "live sessions in the session store", registry=REGISTRY)
SESSIONS_OPENED = Counter("robocritic_sessions_opened", "sessions opened", registry=REGISTRY)
SESSIONS_ENDED = Counter(
    "robocritic_sessions_ended", "sessions ended, by outcome", ["outcome"], registry=REGISTRY
)
RPC_ERRORS = Counter(
    "robocritic_rpc_errors", "RPCs answered with an error status", ["method", "code"], registry=REGISTRY
)

_BATCH = (1, 2, 3, 4, 6, 8, 16, 32, 64)
BATCH_SIZE = {
    model: Histogram(
        f"robocritic_{model}_batch_size",
        f"requests per batched {model} call (in process)",
        buckets=_BATCH,
        registry=REGISTRY,
    )
    for model in ("policy", "critic")
}

step_log = logging.getLogger("services.orchestrator.steps")


def critic_load(k: int, debias: bool, indexed: bool) -> tuple[int, int]:
    """(pairs, vision encodings) of one step's tournament over ``k`` candidates: C(K,2) pairs (twice with
    debiasing); an indexed critic (``compare_set``) encodes each of the K frames once, a plain one both
    images of every pair (the same accounting as ``CriticDeployment``)."""
    pairs = k * (k - 1) // 2 * (2 if debias else 1)
    return pairs, (k if indexed else 2 * pairs) if pairs else 0


def observe_step(reply: Any, *, debias: bool = False, indexed_critic: bool = False) -> None:
    """Count one answered step (a ``StepReply``) and log its one-line summary."""
    r = reply.result
    tm = r.timings_ms
    for stage in ("policy", "fps", "world_model", "critic", "pace"):
        if stage in tm:
            STEP_SECONDS.labels(stage).observe(tm[stage] / 1e3)
    STEP_SECONDS.labels("plan").observe(tm.get("total", 0.0) / 1e3)
    STEP_SECONDS.labels("queue").observe(reply.queue_ms / 1e3)
    STEP_SECONDS.labels("total").observe(reply.total_ms / 1e3)
    result = "base" if not reply.steering else ("fallback" if r.fallback else "steered")
    STEPS.labels(result).inc()
    if r.fallback:
        FALLBACKS.labels(r.fallback_reason or "unknown").inc()
    elif reply.steering:
        for how in ([r.selection] if r.selection else []) + (["kept_base"] if r.kept_base else []):
            SELECTIONS.labels(how).inc()
    sp = getattr(reply, "speculation", None)
    if sp is not None:
        SPECULATIONS.labels(sp.result).inc()
        if sp.result == "hit":
            SPECULATION_SAVED.observe(sp.saved_ms / 1e3)
    k = 0 if r.candidate_indices is None else len(r.candidate_indices)
    if r.result is not None and (len(r.arrived) or k) > 1:  # a partial step asked about the arrived only
        pairs, enc = critic_load(len(r.arrived) or k, debias, indexed_critic)
        CRITIC_PAIRS.observe(pairs)
        CRITIC_ENCODINGS.observe(enc)
    timings = {name: round(float(v), 2) for name, v in tm.items()}
    timings.update(queue=round(reply.queue_ms, 2), total=round(reply.total_ms, 2))
    summary = {
        "chosen_index": int(r.chosen_index) if result == "steered" else -1,
        "fallback": bool(r.fallback),
        "fallback_reason": r.fallback_reason,
        "selection": r.selection,
        "fps_spread": round(float(r.fps_spread), 4),
        "candidates": k,
        "dropped": int(reply.dropped),
        "speculation": sp.result if sp is not None else "",
        "timings_ms": timings,
    }
    if r.fallback:
        step_log.info(
            "step fell back to the base sample (%s): %s", r.fallback_reason, r.fallback_detail, extra=summary
        )
    else:
        step_log.debug(
            "step planned (%s, candidate %d of %d) in %.1f ms",
            result,
            summary["chosen_index"],
            k,
            reply.total_ms,
            extra=summary,
        )


def observe_dropped(n: int) -> None:
    if n > 0:
        DROPPED.inc(n)


def session_opened(live: int | None) -> None:
    SESSIONS_OPENED.inc()
    if live is not None:
        ACTIVE_SESSIONS.set(live)


def session_ended(outcome: str, live: int | None) -> None:
    SESSIONS_ENDED.labels(outcome).inc()
    if live is not None:
        ACTIVE_SESSIONS.set(live)


def set_active_sessions(live: int) -> None:
    ACTIVE_SESSIONS.set(live)


def rpc_error(method: str, code: str) -> None:
    RPC_ERRORS.labels(method, code).inc()


def batch_formed(model: str, size: int) -> None:
    """One batch of ``size`` requests ran on ``model`` ("policy" or "critic")."""
    BATCH_SIZE[model].observe(size)


def render() -> tuple[bytes, str]:
    """The registry in Prometheus' text format, and its content type."""
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST


def start_metrics_server(port: int, host: str = "0.0.0.0") -> tuple[Any, int]:
    """Serve ``/metrics`` of this registry on its own port (a thread); ``port`` 0 picks a free one. Returns
    ``(server, bound_port)``; ``server.shutdown()`` stops it."""
    server, _thread = start_http_server(port, addr=host, registry=REGISTRY)
    return server, int(server.server_port)
