"""One arm's latency-feature figures for issue 19's reports (the demo's ``arms`` block): success ± its
binomial standard error over the episodes, the robot's idle time per re-plan (the round trip it waited
for each chunk: with a real-time robot, what pipelined steering hides), the episode's wall time,
world-model calls per episode, the speculation hit rate and the seam jerk; the same per task, and per
episode the FPS spreads and which re-plans the adaptive trigger skipped (what a per-task threshold is
chosen from)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from services.experiments.option_report import option_summary


def arm_summary(results: Sequence[Any]) -> dict[str, Any]:
    tasks = sorted({r.task for r in results})
    return {
        **_figures(results),
        "tasks": {t: _task_figures([r for r in results if r.task == t]) for t in tasks},
        "per_episode": [
            {
                "task": r.task,
                "ic": r.ic,
                "seed": r.seed,
                "success": bool(r.success),
                "replans": r.replans,
                "skipped": r.skipped,
                "fps_spread": [round(float(v), 4) for v in r.fps_spread],
            }
            for r in results
        ],
    }


_TASK_KEYS = (
    "episodes",
    "success",
    "se",
    "wm_calls_per_episode",
    "wm_candidates_per_episode",
    "replans",
    "skipped_rate",
    "fps_spread",
)


def _task_figures(results: Sequence[Any]) -> dict[str, Any]:
    f = _figures(results)
    return {k: f[k] for k in _TASK_KEYS}


def _figures(results: Sequence[Any]) -> dict[str, Any]:
    n = len(results)
    p = float(np.mean([r.success for r in results])) if n else float("nan")
    waits = [ms for r in results for ms in r.step_ms]
    replans = sum(r.replans for r in results)
    hits, misses = sum(r.spec_hits for r in results), sum(r.spec_misses for r in results)
    opts = option_summary(results)
    return {
        "episodes": n,
        "success": p if n else None,
        "se": float(np.sqrt(p * (1 - p) / n)) if n > 1 else None,
        "idle_s_per_replan": float(np.mean(waits)) / 1e3 if waits else None,
        "idle_s_p50": float(np.percentile(waits, 50)) / 1e3 if waits else None,
        "episode_wall_s": float(np.mean([r.wall_s for r in results])) if n else None,
        "wm_calls_per_episode": opts["wm_calls_per_episode"],
        "wm_candidates_per_episode": opts["wm_candidates_per_episode"],
        "reduced": opts["reduced"],
        "spec_hit_rate": hits / replans if replans and (hits or misses) else None,
        "spec_miss_rate": misses / replans if replans and (hits or misses) else None,
        # A miss also pays for the discarded plan (a sync model's call cannot be interrupted).
        "idle_s_on_hit": _mean_wait(results, "hit"),
        "idle_s_on_miss": _mean_wait(results, "miss"),
        "seam_jerk": opts["seam_jerk"],
        "replans": replans,
        "skipped_rate": opts["skipped_rate"],
        "fps_spread": opts["fps_spread"],
    }


def _mean_wait(results: Sequence[Any], outcome: str) -> float | None:
    waits = [ms for r in results for ms, o in zip(r.step_ms, r.speculation, strict=False) if o == outcome]
    return float(np.mean(waits)) / 1e3 if waits else None
