"""``FramePredConfig``: every shape and knob of one trained frame predictor, saved as its ``config.json``."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
FORMAT = "robocritic.framepred"
OBJECTIVES = ("regression", "flow")


@dataclass(frozen=True)
class FramePredConfig:
    tasks: tuple[str, ...]
    camera: str = "corner+gripperPOV"  # the camera spec whose composite frames it reads and predicts
    out_size: int = 128  # per-view size of the frames it returns (what the critic was trained on)
    resolution: int = 64  # per-view size it predicts at (upsampled to out_size)
    horizon: int = 32
    action_dim: int = 4
    state_dim: int = 39
    # Observation vectors predicted after these many steps of the chunk (execute_steps for pipelining,
    # and the whole chunk).
    state_steps: tuple[int, ...] = (16, 32)
    widths: tuple[int, ...] = (32, 64, 128)
    cond_dim: int = 256
    norm_groups: int = 8
    attention_heads: int = 4
    # regression: one forward; flow: rectified flow from noise to the frame change, the net predicting the
    # clean change (x0-prediction: stable in a few steps), flow_steps Euler steps
    objective: str = "regression"
    flow_steps: int = 4
    # Loss weights: image L1 is 1; its spatial-gradient L1; extra weight where the frame changes
    # (moving parts are a few percent of the pixels and are what the critic must see); state MSE.
    grad_weight: float = 1.0
    change_weight: float = 4.0
    state_weight: float = 0.5
    # Critic distillation (critic_loss.py): weight of the pair term (the critic's answers on predicted
    # frames vs on real ones) and of its encoder-feature term; 0 trains on pixels and states alone.
    critic_weight: float = 0.0
    critic_feature_weight: float = 0.0
    # The number of policy samples N this model is measured to steer best among (0: the settings'): a
    # model whose candidates' predictions differ less than their outcomes picks among FPS's extreme
    # candidates of a large N almost at random. The commands that choose a world model for a run (demo,
    # eval steering) apply it unless steering.num_samples is given (docs/framepred.md).
    steer_samples: int = 0
    extra: dict[str, Any] = field(default_factory=dict)  # training provenance (not read by the model)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.resolution % 2 ** len(self.widths) or self.out_size % self.resolution:
            raise ValueError(
                f"resolution {self.resolution} must be divisible by 2**{len(self.widths)} and "
                f"divide out_size {self.out_size}"
            )
        if self.horizon % 4:
            raise ValueError(f"horizon must be a multiple of 4, got {self.horizon}")
        if any(not 0 < s <= self.horizon for s in self.state_steps):
            raise ValueError(f"state_steps {self.state_steps} must lie in 1..horizon ({self.horizon})")
        if self.steer_samples < 0:
            raise ValueError(f"steer_samples must be >= 0, got {self.steer_samples}")
        if any(w % self.norm_groups for w in self.widths):
            raise ValueError(f"widths {self.widths} must be multiples of norm_groups {self.norm_groups}")

    @property
    def views(self) -> int:
        return len(self.camera.split("+"))

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FramePredConfig:
        d = {k: v for k, v in d.items() if k != "format"}
        for k in ("tasks", "state_steps", "widths"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def save(self, folder: str | Path) -> None:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / CONFIG_FILE).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> FramePredConfig:
        path = Path(folder) / CONFIG_FILE
        d = json.loads(path.read_text())
        if d.get("format") != FORMAT:
            raise ValueError(f"{path}: not a frame-predictor config (format {d.get('format')!r})")
        return cls.from_dict(d)


def is_framepred_folder(path: str | Path) -> bool:
    p = Path(path) / CONFIG_FILE
    try:
        return p.is_file() and json.loads(p.read_text()).get("format") == FORMAT
    except (OSError, ValueError):
        return False
