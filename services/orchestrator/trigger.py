"""The learned adaptive trigger (issue 19): a logistic model of P(this re-plan is decisive) from what the
step knows before any world-model call, the K candidates and the re-plan's index.

A re-plan is decisive when the choice among its K candidates changes the episode's outcome
(``bench/replan_value.py`` measures it by forcing each candidate; ``bench/trigger_features.py --fit-out``
fits this model). The FPS spread alone ranks decisive re-plans well only up to a point: past ~30% of
re-plans skipped it reaches the fine, slow motions (a grasp, a final push) whose candidates barely differ
but decide the episode; the model weighs the spread of the executed part, the gripper's, and how far
into the episode the re-plan is. A model may also name the policy's whole draw's dispersion
(``n_p50``) and values of the robot's proprio state, ``state[i]``
(the newest frame's i-th value: which phase of the task the robot is in, its gripper's opening, say),
which only its robot's layout gives meaning to. A team fits it on labels from their own steered episodes
(``bench/replan_value.py --prefix steered``); docs/steering.md has what each fit did in the loop.

numpy only: no ray, grpc, fastapi or torch (tests/unit/orchestrator/test_purity.py enforces it).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.types import Observation
from services.orchestrator.choice import fps_spread

FEATURES = ("spread", "spread_exec", "grip_spread", "replan")  # the default set, from the candidates
# Also known: the N draws' median pairwise distance (a median of N^2 / 2: taken only for a model naming it).
DRAW_FEATURES = ("n_p50",)
_STATE = re.compile(r"state\[(0|[1-9][0-9]{0,4})\]")


def state_index(name: str) -> int | None:
    """``i`` of a ``state[i]`` feature; None for any other name."""
    m = _STATE.fullmatch(name)
    return int(m.group(1)) if m else None


def known_feature(name: str) -> bool:
    """A name a trigger model may read: the candidates', the draw's, or ``state[i]``."""
    return name in FEATURES or name in DRAW_FEATURES or state_index(name) is not None


def state_features(state: np.ndarray, names: Sequence[str]) -> dict[str, float] | None:
    """The ``state[i]`` features among ``names``, from the newest frame of ``state`` (``[S]`` or
    ``[T, S]``); None when the state has no index ``i`` (a robot of another layout)."""
    idx = {n: i for n in names if (i := state_index(n)) is not None}
    if not idx:
        return {}
    frame = np.asarray(state, dtype=np.float64)
    frame = frame.reshape(-1) if frame.ndim < 2 else frame[-1]
    if max(idx.values()) >= frame.shape[0]:
        return None
    return {n: float(frame[i]) for n, i in idx.items()}


def draw_features(distances: np.ndarray) -> dict[str, float]:
    """``n_p50``: the median pairwise distance of the policy's N draws, from their ``[N, N]``
    ``chunk_distances`` (the matrix FPS picks from). FPS's spread is the draw's extremes; the median is how
    unsure the policy is as a whole (0 for one draw)."""
    n = len(distances)
    return {"n_p50": float(np.median(distances[np.triu_indices(n, 1)])) if n > 1 else 0.0}


def trigger_features(
    candidates: np.ndarray,
    weights: np.ndarray,
    execute_steps: int,
    seq: int,
    gripper_dims: Sequence[int],
    spread: float | None = None,
) -> dict[str, float]:
    """``spread``: the K candidates' FPS spread over the whole chunk; ``spread_exec``: over the part the
    robot executes; ``grip_spread``: the range over candidates of the mean gripper command while executed
    (the first gripper dim; 0 without one); ``replan``: the step's seq, the re-plan's index in its episode.
    ``spread``: the chunk's spread when the caller has it already (the steerer does)."""
    cands = np.asarray(candidates, dtype=np.float64)
    e = max(1, min(int(execute_steps), cands.shape[1]))
    grip = 0.0
    if gripper_dims and len(cands):
        g = cands[:, :e, gripper_dims[0]].mean(axis=1)
        grip = float(g.max() - g.min())
    return {
        "spread": fps_spread(cands, weights) if spread is None else float(spread),
        "spread_exec": fps_spread(cands[:, :e], weights),
        "grip_spread": grip,
        "replan": float(seq),
    }


@dataclass(frozen=True)
class TriggerModel:
    """``P(decisive) = sigmoid(bias + sum_i weights_i (x_i - mean_i) / scale_i)`` over its ``features``
    (:data:`FEATURES` unless the file names others); ``skip_score``: the P below which its fit skips (the
    share of re-plans it chose, in ``fit``)."""

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    skip_score: float
    fit: Mapping[str, Any]
    features: tuple[str, ...] = FEATURES

    def p_decisive(self, features: Mapping[str, float]) -> float:
        z = self.bias + sum(
            w * (features[f] - m) / s
            for f, m, s, w in zip(self.features, self.mean, self.scale, self.weights, strict=True)
        )
        return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))

    def undecisive(
        self,
        obs: Observation,
        distances: np.ndarray,
        candidates: np.ndarray,
        weights: np.ndarray,
        execute_steps: int,
        gripper_dims: Sequence[int],
        spread: float,
        skip_score: float,
    ) -> bool:
        """Whether the step may skip: P(this re-plan decides the episode) below ``skip_score`` (0: never).
        A robot whose state lacks a ``state[i]`` this model reads is never skipped by it. ``distances``:
        the N draws' ``chunk_distances``."""
        if skip_score <= 0:
            return False
        proprio = state_features(obs.state, self.features)
        if proprio is None:
            return False
        feats = trigger_features(candidates, weights, execute_steps, obs.seq, gripper_dims, spread)
        if any(f in DRAW_FEATURES for f in self.features):
            feats.update(draw_features(distances))
        return self.p_decisive({**feats, **proprio}) < skip_score

    def to_dict(self) -> dict[str, Any]:
        return {
            "features": list(self.features),
            "mean": list(self.mean),
            "scale": list(self.scale),
            "weights": list(self.weights),
            "bias": self.bias,
            "skip_score": self.skip_score,
            "fit": dict(self.fit),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TriggerModel:
        """Checked: the features distinct names :func:`known_feature` knows, every number finite, scales > 0."""
        names = d.get("features")
        if (
            not isinstance(names, list)
            or not names
            or len(set(map(str, names))) != len(names)
            or not all(isinstance(n, str) and known_feature(n) for n in names)
        ):
            raise ValueError(
                f"trigger model features must be distinct names of {list(FEATURES + DRAW_FEATURES)} or state[i],"
                f" got {names!r}"
            )
        vecs = {}
        for name in ("mean", "scale", "weights"):
            v = d.get(name)
            if not isinstance(v, list) or len(v) != len(names):
                raise ValueError(f"trigger model {name} must be a list of {len(names)} numbers")
            vecs[name] = tuple(_finite(x, name) for x in v)
        if min(vecs["scale"]) <= 0:
            raise ValueError("trigger model scale must be > 0")
        skip = _finite(d.get("skip_score"), "skip_score")
        if not 0.0 <= skip <= 1.0:
            raise ValueError(f"trigger model skip_score must be within [0, 1], got {skip}")
        fit = d.get("fit", {})
        return cls(
            vecs["mean"],
            vecs["scale"],
            vecs["weights"],
            _finite(d.get("bias"), "bias"),
            skip,
            dict(fit) if isinstance(fit, Mapping) else {},
            tuple(names),
        )

    @classmethod
    def load(cls, path: str | Path) -> TriggerModel:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, ValueError, TypeError, AttributeError) as exc:
            raise ValueError(f"steering.skip_model {str(path)!r}: {exc}") from None


def _finite(x: Any, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise ValueError(f"trigger model {name} must be finite numbers, got {x!r}")
    return float(x)
