"""What a steered session's recording holds: the stage timing names, and the one ``kind="steered"`` episode
built from a session's per-re-plan step records (``services/orchestrator/recording.py`` writes them; the
viewer reads the episode). Here, beside the format, so that a reader of recordings needs neither the
orchestrator nor the simulator.

The episode: one frame per re-plan (``frame_steps`` = cumulative executed steps), ``success`` from the
outcome label, and the steering records as ``x_`` extras (``replan_steps``, ``chunks``, ``candidates``,
``pred_frames``, ``votes``, ``pairwise``, ``timings_ms`` in ``TIMING_NAMES`` order, ...); ``meta`` holds the
session id, outcome, options, camera and ``timing_names``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.episodes.episode import Episode
from services.episodes.smoothness import seam_jerk


def finite_or_none(x: float) -> float | None:
    """JSON has no NaN: an episode without a chunk boundary has no seam jerk (null)."""
    return x if np.isfinite(x) else None


TIMING_NAMES = ("policy", "fps", "world_model", "critic", "total", "queue")


def _stack(items: list[np.ndarray | None], fill: float, dtype: Any) -> np.ndarray:
    """Stack per-step arrays, padding missing ones (and shorter K) with ``fill``; shapes beyond the
    first axis must otherwise agree with the first present item."""
    present = [a for a in items if a is not None]
    if not present:
        return np.zeros((len(items), 0), dtype)
    k = max(a.shape[0] for a in present)
    tail = present[0].shape[1:]
    out = np.full((len(items), k, *tail), fill, dtype)
    for i, a in enumerate(items):
        if a is not None and a.shape[1:] == tail:
            out[i, : a.shape[0]] = a
    return out


def build_episode(steps: list[dict[str, Any]], info: dict[str, Any], outcome: str) -> Episode | None:
    """One ``kind="steered"`` episode from a session's step records (sorted by seq, last one per seq wins)."""
    by_seq = {int(s["seq"]): s for s in steps}
    steps = [by_seq[q] for q in sorted(by_seq)]
    if not steps:
        return None
    execs = [int(s["execute_steps"]) for s in steps]
    replan = np.concatenate([[0], np.cumsum(execs)[:-1]]).astype(np.int32)
    t = int(sum(execs))
    actions = np.concatenate([s["actions"][:e] for s, e in zip(steps, execs, strict=True)]).astype(np.float32)
    newest = [np.asarray(s["obs_state"], np.float32).reshape(-1, s["obs_state"].shape[-1])[-1] for s in steps]
    states = np.empty((t + 1, newest[0].shape[0]), np.float32)
    known = np.zeros(t + 1, np.bool_)
    for r, st in zip(
        replan, newest, strict=True
    ):  # zero-order hold between re-plans; x_state_known marks truth
        states[r:] = st
        known[r] = True
    successes = np.zeros(t, np.bool_)
    if outcome == "success" and t:
        successes[-1] = True
    imgs = [s.get("obs_image") for s in steps]
    shape = next((i.shape for i in imgs if i is not None), None)
    keep = [j for j, i in enumerate(imgs) if i is not None and i.shape == shape]
    frames = np.stack([np.asarray(imgs[j]) for j in keep]) if keep else np.zeros((0, 1, 1, 3), np.uint8)
    pred = [s.get("pred_frames") for s in steps]
    extras: dict[str, np.ndarray] = {
        "replan_steps": replan,
        "seq": np.array([int(s["seq"]) for s in steps], np.int64),
        "chunks": _stack([s["actions"] for s in steps], np.nan, np.float32),
        "execute_steps": np.array(execs, np.int32),
        "chosen_index": np.array([int(s["chosen_index"]) for s in steps], np.int32),
        "fallback": np.array([bool(s["fallback"]) for s in steps], np.bool_),
        "fallback_reason": np.array([str(s["fallback_reason"]) for s in steps]).astype("<U32"),
        "fallback_detail": np.array([str(s["fallback_detail"]) for s in steps]).astype("<U300"),
        "candidates": _stack([s.get("candidates") for s in steps], np.nan, np.float32),
        "candidate_indices": _stack([s.get("candidate_indices") for s in steps], -1, np.int32),
        "pred_frames": _stack(pred, 0, np.uint8),
        "pred_frames_valid": np.array([p is not None for p in pred], np.bool_),
        "votes": _stack([s.get("votes") for s in steps], np.nan, np.float32),
        "pairwise": _stack([s.get("pairwise") for s in steps], np.nan, np.float32),
        "timings_ms": np.stack([s["timings_ms"] for s in steps]).astype(np.float32),
        "dropped": np.array([int(s["dropped"]) for s in steps], np.int64),
        "obs_timestamp": np.array([float(s["obs_timestamp"]) for s in steps], np.float64),
        "state_known": known,
        # issue 19's steering options (absent in recordings made before them: defaults)
        "selection": np.array([str(s.get("selection", "")) for s in steps]).astype("<U16"),
        "fps_spread": np.array([float(s.get("fps_spread", 0.0)) for s in steps], np.float32),
        "switch_margin": np.array([float(s.get("switch_margin", 0.0)) for s in steps], np.float32),
        "kept_base": np.array([bool(s.get("kept_base", False)) for s in steps], np.bool_),
        "arrived": _stack([s.get("arrived") for s in steps], True, np.bool_),
        "seam_distances": _stack([s.get("seam_distances") for s in steps], np.nan, np.float32),
        # pipelined steering ("" when the session did not speculate)
        "speculation": np.array([str(s.get("speculation", "")) for s in steps]).astype("<U8"),
        "speculation_distance": np.array(
            [float(s.get("speculation_distance", 0.0)) for s in steps], np.float32
        ),
        "speculation_saved_ms": np.array(
            [float(s.get("speculation_saved_ms", 0.0)) for s in steps], np.float32
        ),
    }
    task = str(steps[0]["task"]) or str(info.get("options", {}).get("task", ""))
    meta = {
        "session_id": info.get("session_id", ""),
        "outcome": outcome,
        "client": info.get("client", ""),
        "options": info.get("options", {}),
        "camera": str(steps[keep[0]]["camera"]) if keep else "",
        "steps": len(steps),
        "fallbacks": int(extras["fallback"].sum()),
        "dropped": int(extras["dropped"].sum()),
        "timing_names": list(TIMING_NAMES),
        "seam_jerk": finite_or_none(seam_jerk(actions, replan)),
        "skipped": int(np.sum(extras["selection"] == "skipped")),
        "partial": int(np.sum(extras["selection"] == "partial")),
        "reduced": int(np.sum(extras["selection"] == "reduced")),
        "speculation_hits": int(np.sum(extras["speculation"] == "hit")),
    }
    return Episode(
        task=task,
        ic=-1,
        seed=int(info.get("options", {}).get("seed", 0)),
        kind="steered",
        states=states,
        actions=actions.reshape(t, -1),
        rewards=np.zeros(t, np.float32),
        successes=successes,
        frames=frames,
        frame_steps=replan[keep].astype(np.int32),
        frame_stride=max(1, execs[0]),
        extras=extras,
        meta=meta,
    )
