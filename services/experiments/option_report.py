"""What issue 19's steering options did in a run of episodes, for ``eval steering``'s report: the seam
jerk, world-model calls per episode (a re-plan the adaptive trigger skipped calls none), how often the
trigger skipped, the anytime tournament was partial and the conservative switch kept candidate 0, and
the distributions of the FPS spread (to choose ``skip_spread``) and of the winner's margin over
candidate 0 (to choose ``switch_delta``). Also how ``--arm-set NAME.KEY=VALUE`` gives one arm its own
steering options.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from services.orchestrator.choice import SEAM_MODES

# The steering settings an arm may set for itself (the rest are the run's, from the settings).
ARM_OPTIONS = (
    "skip_spread",
    "skip_score",
    "skip_carry",
    "trigger_k",
    "skip_budget",
    "switch_delta",
    "anytime",
    "seam",
    "seam_weight",
    "debias",
    "num_samples",
    "num_candidates",
)


def parse_arm_set(items: Sequence[str], arms: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``NAME.KEY=VALUE`` items -> per arm ``{KEY: value}`` (booleans ``true``/``false``, numbers, else
    the text); ``ValueError`` naming the item for an unknown arm or option."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, sep, text = item.partition("=")
        name, dot, key = target.rpartition(".")
        if not sep or not dot or not name:
            raise ValueError(f"bad --arm-set {item!r}: expected NAME.KEY=VALUE")
        if name not in arms:
            raise ValueError(f"--arm-set {item!r}: no arm {name!r} (arms: {', '.join(arms)})")
        if key not in ARM_OPTIONS:
            raise ValueError(f"--arm-set {item!r}: {key!r} is not one of {', '.join(ARM_OPTIONS)}")
        value = _value(text)
        if key == "seam" and value not in SEAM_MODES:
            raise ValueError(f"--arm-set {item!r}: seam must be one of {', '.join(SEAM_MODES)}")
        out.setdefault(name, {})[key] = value
    return out


def _value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _quantiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    q = np.percentile(np.asarray(values, np.float64), [10, 50, 90])
    return {"p10": float(q[0]), "p50": float(q[1]), "p90": float(q[2]), "n": len(values)}


def option_summary(results: Sequence[Any]) -> dict[str, Any]:
    """Over ``EpisodeResult`` s: means per episode and the per re-plan distributions."""
    n = max(len(results), 1)
    replans = sum(r.replans for r in results)
    jerks = [r.seam_jerk for r in results if r.seam_jerk is not None]
    # The base and oracle arms record no steering step (a remote base robot records spreads of 0).
    steered = any(v > 0 for r in results for v in r.fps_spread)
    return {
        "seam_jerk": float(np.mean(jerks)) if jerks else None,
        "wm_calls_per_episode": (replans - sum(r.skipped for r in results)) / n if steered else None,
        "skipped_rate": sum(r.skipped for r in results) / replans if steered and replans else None,
        # The world model's work: a reduced step predicts trigger_k candidates, a full one K.
        "wm_candidates_per_episode": sum(r.predicted for r in results) / n if steered else None,
        "partial": sum(r.partial for r in results),
        "reduced": sum(r.reduced for r in results),
        "kept_base": sum(r.kept_base for r in results),
        "fps_spread": _quantiles([v for r in results for v in r.fps_spread]),
        "switch_margin": _quantiles([v for r in results for v in r.switch_margin]),
    }
