"""A tiny frame-predictor config and a synthetic, learnable branch dataset: two 16 px views; the terminal
frame is the start frame with a bright square whose side (left/right half of each view) is the sign of
the chunk's summed x action, and the observation vector moves by the summed actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.critic.models.compact import CompactCritic
from services.worldmodel.framepred.config import FramePredConfig
from services.worldmodel.framepred.data import BranchSamples
from services.worldmodel.framepred.training import TrainOptions

TASKS = ("push-v3", "hammer-v3")
SIZE = 16


def tiny_config(**kw) -> FramePredConfig:
    base = dict(
        tasks=TASKS,
        out_size=SIZE,
        resolution=SIZE,
        horizon=8,
        action_dim=4,
        state_dim=6,
        state_steps=(4, 8),
        widths=(8, 16),
        cond_dim=32,
        norm_groups=4,
        attention_heads=2,
    )
    return FramePredConfig(**{**base, **kw})


def tiny_options(**kw) -> TrainOptions:
    base = dict(
        batch_size=16, lr=3e-3, warmup=5, ema=0.9, eval_every=20, log_every=10, save_every=10, eval_samples=16
    )
    return TrainOptions(**{**base, **kw})


def render(start: np.ndarray, right: bool) -> np.ndarray:
    out = start.copy()
    for v in range(2):
        x = v * SIZE + (SIZE // 2 if right else 0)
        out[4:10, x + 2 : x + 7] = 255
    return out


def samples(n: int, seed: int = 0, groups_of: int = 2) -> BranchSamples:
    rng = np.random.default_rng(seed)
    start = (rng.integers(0, 60, (n, SIZE, 2 * SIZE, 3))).astype(np.uint8)
    for i in range(1, n):  # candidates of a group share their start
        if i % groups_of:
            start[i] = start[i - 1]
    actions = rng.uniform(-1, 1, (n, 8, 4)).astype(np.float32)
    right = actions[:, :, 0].sum(1) > 0
    end = np.stack([render(s, r) for s, r in zip(start, right, strict=True)])
    state0 = rng.normal(size=(n, 6)).astype(np.float32)
    future = np.stack(
        [
            state0 + np.pad(actions[:, :4].sum(1), ((0, 0), (0, 2))),
            state0 + np.pad(actions.sum(1), ((0, 0), (0, 2))),
        ],
        axis=1,
    ).astype(np.float32)
    return BranchSamples(
        frames0=start,
        frames1=end,
        actions=actions,
        state0=state0,
        future=future,
        task=np.ones(n, np.int64),
        success=right,
        progress=right.astype(np.float32),
        group=np.arange(n) // groups_of,
        episode=np.arange(n),
        ic=np.arange(n) // groups_of,
    )


def tiny_critic(folder: Path) -> Path:
    """A random two-view compact critic at ``SIZE`` px, saved; its task order differs from ``TASKS`` (the
    frame predictor's), so a task map by name is exercised."""
    critic = CompactCritic.create(
        ("hammer-v3", "push-v3"),
        seed=3,
        resolution=SIZE,
        widths=(8, 16),
        strides=(2, 2),
        head_width=8,
        task_dim=4,
        norm_groups=4,
        pixel_diff=True,
        pixel_diff_widths=(8,),
        camera="corner+gripperPOV",
        frame_views=2,
    )
    with torch.no_grad():  # a fresh critic answers ~0.5 to everything: make its answers differ
        critic.net.mlp[-1].weight.mul_(20.0)
    return critic.save(folder)
