"""What a trained action-conditioned world model is, as saved next to its weights, and the one mapping from
control-step actions to per-frame conditioning vectors that training and serving share. numpy only."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

CONFIG_NAME = "action_config.json"
ACTION_WEIGHTS_NAME = "action_blocks.safetensors"
LORA_WEIGHTS_NAME = "lora.safetensors"

# Attention and FF projections of the dual-stream DiT blocks only (the paper's "LoRA on pretrained
# blocks"): the embedders, refiner and output head stay frozen and exactly pretrained.
LORA_TARGET_REGEX = (
    r".*transformer_blocks\.\d+\.(attn\.(to_q|to_k|to_v|to_out\.0|add_q_proj|add_k_proj|add_v_proj|to_add_out)"
    r"|ff\.net\.(0\.proj|2)|ff_context\.net\.(0\.proj|2))"
)


@dataclass
class ActionConfig:
    """Hyper-parameters of the action blocks and of the clips they were trained on.

    ``action_dim`` is the width of one *per-frame* conditioning vector: ``frame_stride`` control-step actions
    of ``step_action_dim`` each, flattened (see ``frame_inputs``). The paper conditions on one 7-DoF arm
    state per frame (``frame_stride=1``, ``step_action_dim=7``).
    """

    step_action_dim: int = 7
    frame_stride: int = 1
    token_dim: int = 512
    encoder_layers: int = 4
    encoder_heads: int = 8
    xattn_dim: int = 512
    xattn_heads: int = 8
    rope_theta: float = 10000.0
    # The VAE's temporal compression: latent frame k ends at pixel frame k * temporal_ratio.
    temporal_ratio: int = 4
    num_frames: int = 33
    height: int = 480
    width: int = 848
    prompt_template: str = "{task}"
    # Token budgets of the Qwen2.5-VL prompt and the ByT5 glyph text (the pipeline pads to 1000 and 256).
    # Padding is masked out of every attention, so a budget that fits the prompt changes nothing but the
    # cost: 1000 padded text tokens are ~10% of a 848x480x33 DiT step.
    prompt_tokens: int = 128
    glyph_tokens: int = 32
    lora_rank: int = 64
    lora_alpha: int = 64
    base_model: str = ""

    def __post_init__(self) -> None:
        if (self.num_frames - 1) % self.temporal_ratio:
            raise ValueError(f"num_frames must be 1 + {self.temporal_ratio}k, got {self.num_frames}")
        if self.token_dim % self.encoder_heads or self.xattn_dim % self.xattn_heads:
            raise ValueError("token_dim / xattn_dim must divide by their head counts")
        if (self.xattn_dim // self.xattn_heads) % 2:
            raise ValueError("cross-attention head dim must be even (rotary embedding)")

    @property
    def action_dim(self) -> int:
        return self.step_action_dim * self.frame_stride

    @property
    def steps_per_clip(self) -> int:
        return (self.num_frames - 1) * self.frame_stride

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / CONFIG_NAME
        path.write_text(json.dumps(asdict(self), indent=2) + "\n", encoding="utf-8")
        return path

    @classmethod
    def load(cls, directory: str | Path) -> ActionConfig:
        data = json.loads((Path(directory) / CONFIG_NAME).read_text(encoding="utf-8"))
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"{CONFIG_NAME}: unknown keys {sorted(unknown)}")
        return cls(**data)


def frame_inputs(actions: np.ndarray, stride: int, n_frames: int | None = None) -> np.ndarray:
    """Per-frame conditioning ``[F, stride * A]`` for control-step actions ``[H, A]`` executed from frame 0.

    Frame ``j >= 1`` gets the ``stride`` actions that led from frame ``j-1`` to it, flattened; frame 0 gets
    zeros (it is the given image). A last partial stride is zero-padded. ``n_frames`` (default: enough frames
    to cover ``H``) pads with zero rows, or truncates.
    """
    actions = np.asarray(actions, dtype=np.float32)
    if actions.ndim != 2:
        raise ValueError(f"actions must be [H, A], got {actions.shape}")
    h, a = actions.shape
    covered = math.ceil(h / stride)
    n = covered + 1 if n_frames is None else int(n_frames)
    padded = np.zeros((covered * stride, a), dtype=np.float32)
    padded[:h] = actions
    out = np.zeros((max(n, covered + 1), stride * a), dtype=np.float32)
    out[1 : covered + 1] = padded.reshape(covered, stride * a)
    return out[:n]


def generated_frames(horizon: int, stride: int, temporal_ratio: int) -> tuple[int, int]:
    """``(frames to generate, index of the frame that shows the state after the whole chunk)`` for a chunk of
    ``horizon`` steps: the terminal index is ``ceil(horizon / stride)``, the count is rounded up to the
    ``1 + temporal_ratio * k`` lengths the VAE accepts."""
    terminal = math.ceil(horizon / stride)
    count = 1 + math.ceil(terminal / temporal_ratio) * temporal_ratio
    return count, terminal
