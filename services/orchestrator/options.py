"""Session options: what a client may ask for in OpenSession, the server's defaults and caps, and the
options each step of a session runs with.

Unset options take the ``steering`` section's defaults; set ones are clamped to the ``orchestrator``
section's caps (N, K, the deadline range) and to the policy's horizon; nonsense is an
:class:`~services.orchestrator.errors.InvalidArgument` naming the field.
"""

from __future__ import annotations

import math
import secrets
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from services.common.settings import OrchestratorSettings, SteeringSettings
from services.orchestrator.choice import SEAM_MODES
from services.orchestrator.errors import InvalidArgument
from services.orchestrator.sessions import SESSION_OPTIONS, SessionOptions
from services.orchestrator.steerer import StepOptions

MAX_TASK_CHARS = 2000
_STEP_FIELDS = frozenset(f.name for f in fields(StepOptions))


@dataclass(frozen=True)
class SessionLimitsInfo:
    max_num_samples: int
    max_num_candidates: int
    min_deadline_s: float
    max_deadline_s: float
    idle_timeout_s: float

    @classmethod
    def of(cls, orchestrator: OrchestratorSettings, idle_timeout_s: float) -> SessionLimitsInfo:
        return cls(
            max_num_samples=orchestrator.max_num_samples,
            max_num_candidates=orchestrator.max_num_candidates,
            min_deadline_s=orchestrator.min_deadline_s,
            max_deadline_s=orchestrator.max_deadline_s,
            idle_timeout_s=float(idle_timeout_s),
        )


def _int_at_least(req: Mapping[str, Any], name: str, lo: int = 1) -> int | None:
    """An integer >= ``lo``, or None when unset."""
    if name not in req:
        return None
    v = req[name]
    if isinstance(v, bool) or not isinstance(v, int):
        raise InvalidArgument(f"options.{name}", f"must be an integer, got {v!r}")
    if v < lo:
        raise InvalidArgument(f"options.{name}", f"must be >= {lo}, got {v}")
    return v


def resolve_options(
    requested: Mapping[str, Any], steering: SteeringSettings, limits: SessionLimitsInfo, horizon: int
) -> SessionOptions:
    """Defaults for unset fields (None counts as unset), the server's caps for set ones."""
    unknown = set(requested) - set(SESSION_OPTIONS)
    if unknown:
        raise InvalidArgument(f"options.{sorted(unknown)[0]}", "is not a session option")
    req = {k: v for k, v in requested.items() if v is not None}
    s, lim = steering, limits

    task = str(req.get("task", ""))
    if len(task) > MAX_TASK_CHARS:
        raise InvalidArgument(
            "options.task", f"is {len(task)} characters, over the limit of {MAX_TASK_CHARS}"
        )
    for name in ("steering", "debias", "anytime", "speculate", "skip_carry"):
        if name in req and not isinstance(req[name], bool):
            raise InvalidArgument(f"options.{name}", f"must be a boolean, got {req[name]!r}")
    n_req, k_req = _int_at_least(req, "num_samples"), _int_at_least(req, "num_candidates")
    e_req = _int_at_least(req, "execute_steps")
    t_req = _int_at_least(req, "trigger_k", 0)
    b_req = _int_at_least(req, "skip_budget", 0)
    n_asked = n_req if n_req is not None else s.num_samples
    if k_req is not None and k_req > n_asked:
        raise InvalidArgument("options.num_candidates", f"K={k_req} exceeds num_samples N={n_asked}")
    n = min(n_asked, lim.max_num_samples)
    k = min(k_req if k_req is not None else s.num_candidates, lim.max_num_candidates, n)
    e = min(e_req if e_req is not None else s.execute_steps, horizon)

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
    skip_score = _number(req, "skip_score", s.skip_score, 0.0, 1.0)
    if skip_score > 0 and not s.skip_model:
        raise InvalidArgument("options.skip_score", "this server has no trigger model (steering.skip_model)")
    seam = req.get("seam", s.seam)
    if seam not in SEAM_MODES:
        raise InvalidArgument("options.seam", f"must be one of {', '.join(SEAM_MODES)}, got {seam!r}")
    return SessionOptions(
        task=task,
        steering=bool(req.get("steering", True)),
        num_samples=int(n),
        num_candidates=int(k),
        deadline_s=deadline,
        execute_steps=int(e),
        debias=bool(req.get("debias", s.debias)),
        seed=int(seed),
        skip_spread=_number(req, "skip_spread", s.skip_spread_tasks.get(task, s.skip_spread), 0.0, math.inf),
        switch_delta=_number(req, "switch_delta", s.switch_delta, 0.0, 0.5),
        anytime=bool(req.get("anytime", s.anytime)),
        seam=str(seam),
        seam_weight=_number(req, "seam_weight", s.seam_weight, 0.0, math.inf),
        speculate=bool(req.get("speculate", s.speculate)),
        skip_score=skip_score,
        skip_carry=bool(req.get("skip_carry", s.skip_carry)),
        trigger_k=min(t_req if t_req is not None else s.trigger_k, int(k)),
        skip_budget=b_req if b_req is not None else s.skip_budget,
    )


def _number(req: Mapping[str, Any], name: str, default: float, lo: float, hi: float) -> float:
    """A finite number within ``[lo, hi]`` (``hi`` may be inf), or ``default`` when unset."""
    v = req.get(name, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise InvalidArgument(f"options.{name}", f"must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise InvalidArgument(f"options.{name}", f"must be within [{lo:g}, {hi:g}], got {v}")
    return float(v)


def step_seed(session_seed: int, seq: int) -> int:
    """The policy's seed for step ``seq`` of a session: reproducible per (session seed, seq), distinct
    across steps, independent of which other sessions' steps share a batch."""
    return zlib.crc32(f"{int(session_seed)}|{int(seq)}".encode()) & 0x7FFFFFFF


def step_options(
    base: StepOptions, opts: SessionOptions, budget_s: float, seq: int | None = None, flagged: int = 0
) -> StepOptions:
    """``base`` (the server's steering settings) with what the session chose, the step's time budget, its
    policy seed and how many of the session's steps a trigger flagged so far (the skip budget's)."""
    chosen: dict[str, Any] = {n: getattr(opts, n) for n in SESSION_OPTIONS if n in _STEP_FIELDS}
    chosen.update(
        deadline_s=budget_s,
        seed=None if seq is None else step_seed(opts.seed, seq),
        flagged_so_far=int(flagged),
    )
    return base.with_(**chosen)
