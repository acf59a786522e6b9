"""The cost model behind the latency backends, and the capacity it allows at best.

All durations are **model seconds** (what the real models would take). ``time_scale`` multiplies every one
of them when the latency backends sleep, so a CPU run of a 25 s model finishes in a fraction of that;
reports divide measured times by it again.

Defaults (preset ``paper-a100``) come from the paper's figures: "the video model takes ~25 seconds to
synthesize five videos in parallel (across 8 A100 GPUs and 10 inference steps), and the critic takes ~1
second to generate all pair-wise rankings in parallel (across 8 A100 GPUs)". Read as one video per GPU:
a video costs 25 GPU-seconds and a step's K = 5 videos leave 3 of the 8 GPUs idle. The policy's cost and
the critic's marginal cost per extra step in a batch are assumptions (marked below), not paper figures.

The world model's GPUs are a pool of ``gpus`` slots. A video runs on ``gpus_per_video`` slots for
``video_gpu_s / (gpus_per_video * parallel_efficiency)`` seconds (sequence parallelism when > 1); videos
are placed first come, first served. The critic and the policy are separate serial batch servers (their
own worker groups; their GPU time is not charged to the world model's slots).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class CostModel:
    name: str = "paper-a100"
    # ---- world model (the paper: five 10-step videos in parallel on 8 A100s in ~25 s)
    gpus: int = 8  # GPU slots of one node, all for the video model
    video_gpu_s: float = 25.0  # one video on one GPU
    gpus_per_video: int = 1  # > 1: a video is split across that many slots (sequence parallel)
    parallel_efficiency: float = 0.85  # assumption; applies only when gpus_per_video > 1
    # ---- critic (the paper: ~1 s for all C(5,2) pairs of a step across 8 A100s)
    critic_batch_s: float = 1.0  # one batch holding one step
    critic_per_step_s: float = 0.25  # assumption: each further step in the same batch
    critic_max_batch: int = 8
    # ---- policy (assumption: Diffusion Policy, 100 candidates, a few tens of ms on one GPU)
    policy_batch_s: float = 0.05
    policy_per_obs_s: float = 0.01  # each further observation in the same batch
    policy_max_batch: int = 16
    batch_wait_s: float = 0.005  # how long a batch waits to fill (policy and critic)
    # ---- the robot: executing 16 actions at the paper's 10 Hz before re-planning
    think_s: float = 1.6
    # ---- the policy's candidates: how far apart FPS's K = 5 of them lie (its weighted metric), drawn per
    # step from these (probability, spread) quantiles by linear interpolation, the ends held; empty: the
    # raw uniform noise (spreads ~9-10, which no trigger threshold skips). E.g. fps_spread.json's
    # "all" quantiles: the adaptive trigger (steering.skip_spread) then skips as it would on the testbed.
    spread_quantiles: tuple[tuple[float, float], ...] = ()
    # ---- pipelined steering (session option speculate): the share of observations a robot sends off
    # the world model's prediction (beyond any tolerance: a miss); the rest arrive as predicted (a hit).
    # E.g. the testbed's measured miss share (bench/results/latency_features.json: none with the
    # simulator world model at the documented noise; ~0.7 with the learned one).
    spec_miss_rate: float = 0.0
    # ---- shapes of the outputs
    horizon: int = 32
    action_dim: int = 4
    frame_size: int = 32
    # ---- run-time
    time_scale: float = 1.0  # every sleep is model seconds x time_scale
    stats_file: str = ""  # where the world model writes its slot accounting ("" = nowhere)

    def __post_init__(self) -> None:
        try:  # a JSON round trip gives lists
            quantiles = tuple((float(p), float(v)) for p, v in self.spread_quantiles)
        except (TypeError, ValueError):
            raise ValueError(
                f"cost model field 'spread_quantiles': must be (probability, spread) pairs, got "
                f"{self.spread_quantiles!r}"
            ) from None
        probs = [p for p, _ in quantiles]
        if quantiles and (
            probs != sorted(set(probs))
            or not all(0 <= p <= 1 and v > 0 and math.isfinite(v) for p, v in quantiles)
        ):
            raise ValueError(
                "cost model field 'spread_quantiles': probabilities increasing in [0, 1], spreads > 0"
            )
        object.__setattr__(self, "spread_quantiles", quantiles)
        positive = (
            "gpus",
            "video_gpu_s",
            "gpus_per_video",
            "parallel_efficiency",
            "critic_batch_s",
            "critic_max_batch",
            "policy_batch_s",
            "policy_max_batch",
            "horizon",
            "action_dim",
            "frame_size",
            "time_scale",
        )
        non_negative = ("critic_per_step_s", "policy_per_obs_s", "batch_wait_s", "think_s", "spec_miss_rate")
        for name in positive + non_negative:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"cost model field {name!r}: must be a finite number, got {v!r}")
            if name in positive and v <= 0:
                raise ValueError(f"cost model field {name!r}: must be > 0, got {v!r}")
            if v < 0:
                raise ValueError(f"cost model field {name!r}: must be >= 0, got {v!r}")
        for name in (
            "gpus",
            "gpus_per_video",
            "critic_max_batch",
            "policy_max_batch",
            "horizon",
            "action_dim",
            "frame_size",
        ):
            if not isinstance(getattr(self, name), int):
                raise ValueError(
                    f"cost model field {name!r}: must be an integer, got {getattr(self, name)!r}"
                )
        if self.spec_miss_rate > 1:
            raise ValueError(f"cost model field 'spec_miss_rate': must be <= 1, got {self.spec_miss_rate}")
        if self.parallel_efficiency > 1:
            raise ValueError(
                f"cost model field 'parallel_efficiency': must be <= 1, got {self.parallel_efficiency}"
            )
        if self.gpus_per_video > self.gpus:
            raise ValueError(
                f"cost model field 'gpus_per_video': {self.gpus_per_video} exceeds gpus={self.gpus}"
            )

    # ------------------------------------------------------------------------------------ costs
    @property
    def video_s(self) -> float:
        """Wall time of one video on its ``gpus_per_video`` slots."""
        g = self.gpus_per_video
        return self.video_gpu_s if g == 1 else self.video_gpu_s / (g * self.parallel_efficiency)

    def critic_s(self, steps: int) -> float:
        return self.critic_batch_s + self.critic_per_step_s * max(0, steps - 1)

    def policy_s(self, observations: int) -> float:
        return self.policy_batch_s + self.policy_per_obs_s * max(0, observations - 1)

    def world_model_s(self, k: int) -> float:
        """A lone step's K videos: in waves when K x gpus_per_video exceeds the node."""
        per_wave = max(1, self.gpus // self.gpus_per_video)
        return math.ceil(k / per_wave) * self.video_s

    def lone_step_s(self, k: int) -> float:
        """One step on an idle node: policy, then the K videos, then the critic."""
        return self.policy_s(1) + self.world_model_s(k) + self.critic_s(1)

    def ideal(
        self,
        budget_s: float,
        k: int,
        margin_s: float = 0.05,
        skip_share: float = 0.0,
        reduced_share: float = 0.0,
        reduced_k: int = 0,
    ) -> dict[str, Any]:
        """The most robots any schedule could serve with every step within ``budget_s``.

        Each robot cycles plan -> execute (``think_s``); if every step meets the budget a cycle lasts at
        most ``budget_s + think_s``, so R robots ask for at least R / (budget_s + think_s) steps per second.
        The node finishes at most gpus / (K x gpus_per_video x video_s) steps per second; the critic at most
        max_batch / critic_s(max_batch); the policy likewise. And a lone step must fit the budget at all.

        ``skip_share`` of the steps skipped by the adaptive trigger (policy only, no video or critic): they
        cost the node nothing past the policy but bring their robot back after ``think_s``, so a robot's
        mean cycle shrinks with its load: the video and critic bounds rise by s x think / (1 - s) seconds
        of cycle, not by 1 / (1 - s).

        ``reduced_share`` of the steps run a tournament among ``reduced_k`` candidates (steering.trigger_k):
        they hold their robot like a full step but cost the node ``reduced_k`` videos instead of K, so the
        video bound rises with K over the mean videos per steered step (the critic's by its pairs).
        """
        if not 0.0 <= skip_share < 1.0:
            raise ValueError(f"skip_share must be in [0, 1), got {skip_share}")
        if not (0.0 <= reduced_share <= 1.0 - skip_share + 1e-9 and 0 <= reduced_k <= k):
            raise ValueError(
                f"reduced_share must be in [0, 1 - skip_share] and reduced_k in [0, K], got "
                f"{reduced_share}, {reduced_k}"
            )
        s, r = skip_share, reduced_share
        cycle = budget_s + self.think_s
        mean_cycle = (1.0 - s) * cycle + s * self.think_s  # per step, skipped or steered
        lone = self.lone_step_s(k)
        # What one step costs on average, skipped ones included: videos, and the critic's work in full
        # tournaments (a reduced one asks reduced_k (reduced_k - 1) of the K (K - 1) pair queries).
        full = 1.0 - s - r
        videos = full * k + r * reduced_k
        tournaments = full + r * reduced_k * (reduced_k - 1) / max(k * (k - 1), 1)
        bounds = {
            "world_model": self.gpus / (self.gpus_per_video * self.video_s) * mean_cycle / max(videos, 1e-9),
            "critic": self.critic_max_batch
            / self.critic_s(self.critic_max_batch)
            * mean_cycle
            / max(tournaments, 1e-9),
            "policy": self.policy_max_batch / self.policy_s(self.policy_max_batch) * mean_cycle,
        }
        limit = min(bounds, key=bounds.get)
        robots = 0 if lone > budget_s - margin_s else int(math.floor(bounds[limit] + 1e-9))
        return {
            "robots": robots,
            "skip_share": s,
            "reduced_share": r,
            "reduced_k": reduced_k,
            "lone_step_s": lone,
            "bounds": bounds,
            "limited_by": "lone step over budget" if lone > budget_s - margin_s else limit,
        }

    # ------------------------------------------------------------------------------------ files
    def with_(self, **changes: Any) -> CostModel:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown cost model field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def write(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=1))
        return p

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CostModel:
        if not isinstance(data, dict):
            raise ValueError(f"a cost model must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown cost model field(s) {sorted(unknown)}")
        return cls(**data)

    @classmethod
    def load(cls, path: str | Path | None) -> CostModel:
        """A JSON file written by :meth:`write`; ``None``, ``""`` or a directory: the default preset."""
        if not path or Path(path).is_dir():
            return cls()
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"cost model file not found: {p}")
        return cls.from_dict(json.loads(p.read_text()))


PRESETS: dict[str, CostModel] = {
    # The paper's figures as published: one video per A100.
    "paper-a100": CostModel(),
    # The same models with each video split across all 8 GPUs (sequence parallel; efficiency assumed).
    "paper-a100-sp8": CostModel(name="paper-a100-sp8", gpus_per_video=8),
    # The paper's models on H100: video compute scaled by dense bf16 throughput (~250 vs ~700 TFLOP/s);
    # the critic likewise (1 s -> 0.36 s).
    "paper-h100": CostModel(
        name="paper-h100",
        video_gpu_s=25.0 * 250 / 700,
        critic_batch_s=250 / 700,
        critic_per_step_s=0.25 * 250 / 700,
    ),
    # A step-distilled video model (published: ~75% less time) on the paper's A100 node, one video per GPU.
    "distilled-a100": CostModel(name="distilled-a100", video_gpu_s=25.0 * 0.25),
}


def preset(name: str) -> CostModel:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"--preset: unknown cost model {name!r}; known: {sorted(PRESETS)}") from None
