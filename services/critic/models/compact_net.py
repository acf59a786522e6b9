"""The compact critic's network: its configuration, the siamese CNN and the frame -> input transform.

Architecture (why each part is there):

* **Shared encoder** ``f``: stride-2 3x3 convs (GroupNorm, so a frame's features never depend on the
  other frames in the batch, which keeps ``compare`` exact under reordering) down to a ``1/2^k``
  feature map. No pooling before the comparison: the two maps stay spatially aligned (the camera is
  fixed), so a change of a few pixels (a gripper not quite closed) survives until the head.
* **Pair head** ``s(a, b) = h([f(a), f(b), f(b) - f(a), |f(b) - f(a)|], task)``: difference features make
  fine changes explicit (|d| lights up wherever the two scenes differ, whichever is better); the task
  embedding modulates the fused map (FiLM) and enters the MLP.
* **Antisymmetric logit** ``s(a, b) - s(b, a)``: swapping the images negates the logit exactly, so
  ``compare(a, b) + compare(b, a) == 1`` and position cannot carry a bias.
* **Task vocabulary** saved in config.json; index 0 is ``<unk>``, trained by task dropout, so tasks never
  seen in training get a generic (task-agnostic) critic instead of an error.
* **Camera views**: a frame may be n camera views side by side (``[h, n*h, 3]``, ``SimEnv``'s composite
  camera specs). Each view becomes a ``resolution``-square tile of a ``R x n R`` input; the net is fully
  convolutional up to its pooled head, so one architecture serves any n. The checkpoint records the
  camera spec, the n it expects and the tiles it looks at (``views``); other frames are refused.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

_MEAN, _STD = 0.5, 0.25  # fixed input normalisation (uint8/255 -> roughly unit scale)


@dataclass(frozen=True)
class CompactConfig:
    tasks: tuple[str, ...] = ()  # vocabulary (index 0 = <unk> is implicit)
    resolution: int = 128  # frames are resized (antialiased bilinear) to resolution x resolution
    # Encoder stages (width, stride). A stride >= 4 stage is a patchify conv (kernel = stride): at the
    # input a 3-channel 3x3 conv plus its norm on a full-size map cost 4x more here than the whole rest.
    widths: tuple[int, ...] = (32, 64, 96)
    strides: tuple[int, ...] = (4, 2, 2)  # total stride 16: an 8 x 8 map at 128 px, still unpooled
    head_width: int = 96
    task_dim: int = 32
    norm_groups: int = 8
    eval_batch: int = 64  # compare() works in chunks of this many pairs (bounds memory)
    # A pixel-difference stream: a small conv net on |b - a| at full resolution whose map joins the fused
    # one. The encoder's features are compared only after a stride-4 patchify and normalisation; two
    # frames a few pixels apart (a success and a failure early in an episode) differ there by little.
    pixel_diff: bool = False
    pixel_diff_widths: tuple[int, ...] = (16, 32)
    # The frames it takes are ``frame_views`` camera views side by side, of camera spec ``camera`` ("" = not
    # recorded); it looks at the tiles ``views`` (() = all), e.g. (0,) for a 1-view critic on the
    # composite-frame episodes of a 2-view one. Old checkpoints lack these: one view, all of it.
    camera: str = ""
    frame_views: int = 1
    views: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CompactConfig:
        d = dict(d)
        for k in ("tasks", "widths", "strides", "pixel_diff_widths", "views"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def __post_init__(self) -> None:
        if len(self.widths) != len(self.strides) or not self.widths:
            raise ValueError(
                f"widths {self.widths} and strides {self.strides} must be non-empty, same length"
            )
        if self.frame_views < 1:
            raise ValueError(f"frame_views must be >= 1, got {self.frame_views}")
        if self.camera and len(self.camera.split("+")) != self.frame_views:
            raise ValueError(
                f"camera {self.camera!r} has {len(self.camera.split('+'))} views, frame_views is "
                f"{self.frame_views}"
            )
        if len(set(self.views)) != len(self.views) or not all(0 <= v < self.frame_views for v in self.views):
            raise ValueError(f"views {self.views} must be distinct tiles in [0, {self.frame_views})")

    @property
    def input_views(self) -> int:
        return len(self.views) or self.frame_views

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the net's input: one ``resolution``-square tile per view it looks at."""
        return self.resolution, self.resolution * self.input_views

    @property
    def map_size(self) -> tuple[int, int]:
        """(height, width) of the unpooled feature map the head sees (8 x 8 per view at 128 px)."""

        def out(n: int) -> int:
            for st in self.strides:  # patchify (kernel = stride, no padding) or 3x3 with padding 1
                n = n // st if st >= 4 else (n - 1) // st + 1
            return n

        return out(self.input_size[0]), out(self.input_size[1])


def _conv(cin: int, cout: int, k: int, stride: int, groups: int) -> nn.Sequential:
    pad = 0 if k == stride else k // 2  # patchify convs tile the input exactly
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, pad, bias=False),
        nn.GroupNorm(min(groups, cout), cout),
        nn.ReLU(inplace=True),
    )


class CompactNet(nn.Module):
    def __init__(self, cfg: CompactConfig) -> None:
        super().__init__()
        self.cfg = cfg
        stages, cin = [], 3
        for w, st in zip(cfg.widths, cfg.strides, strict=True):
            stages.append(_conv(cin, w, st if st >= 4 else 3, st, cfg.norm_groups))
            cin = w
        self.encoder = nn.Sequential(*stages)
        hw = cfg.head_width
        self.task_emb = nn.Embedding(len(cfg.tasks) + 1, cfg.task_dim)
        # The fuse layer is a 1x1 conv over [f(a), f(b), f(b) - f(a), |f(b) - f(a)|]. Its linear part is
        # split as P f(a) + Q f(b) + M |d| (the d term folds into P and Q), so P, Q run once per image
        # and M once per pair, instead of a 4C-wide conv per pair and direction.
        self.proj = nn.Conv2d(cin, 2 * hw, 1, bias=False)
        self.diff = nn.Conv2d(cin, hw, 1, bias=False)
        self.fuse = nn.Sequential(nn.GroupNorm(min(cfg.norm_groups, hw), hw), nn.ReLU(inplace=True))
        self.film = nn.Linear(cfg.task_dim, 2 * hw)
        self.reduce = _conv(hw, hw, 3, 2, cfg.norm_groups)
        self.mlp = nn.Sequential(
            nn.Linear(2 * hw + cfg.task_dim, hw), nn.ReLU(inplace=True), nn.Linear(hw, 1)
        )
        nn.init.zeros_(self.film.weight)  # FiLM starts as the identity: conditioning is learned, not imposed
        nn.init.zeros_(self.film.bias)
        self.pixdiff: nn.Module | None = None
        if cfg.pixel_diff:
            # Stride-2 convs, then a patchify conv to the fused map's size (total stride = the encoder's).
            layers, c = [], 3
            for w in cfg.pixel_diff_widths:
                layers.append(_conv(c, w, 3, 2, cfg.norm_groups))
                c = w
            rest = int(np.prod(cfg.strides)) // 2 ** len(cfg.pixel_diff_widths)
            if rest < 1:
                raise ValueError("pixel_diff_widths has more stride-2 stages than the encoder's total stride")
            layers.append(nn.Conv2d(c, hw, rest, rest, bias=False))
            self.pixdiff = nn.Sequential(*layers)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def score(self, pa: torch.Tensor, qb: torch.Tensor, m: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """``s(a, b)`` from P f(a), Q f(b), M |f(b) - f(a)|: how much more progress b shows. [B]"""
        h = self.fuse(pa + qb + m)
        gamma, beta = self.film(emb).chunk(2, dim=1)
        h = h * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
        h = self.reduce(h)
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3)), emb], dim=1)
        return self.mlp(pooled).squeeze(1)

    def features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-frame work, done once per frame however many pairs it is in: f(x), P f(x), Q f(x)."""
        feats = self.encode(x)
        p, q = self.proj(feats).chunk(2, dim=1)
        return feats, p, q

    def pair_logits(
        self,
        feats: torch.Tensor,
        p: torch.Tensor,
        q: torch.Tensor,
        ia: torch.Tensor,
        ib: torch.Tensor,
        emb: torch.Tensor,
        x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Logits of P(frame ib[i] better than frame ia[i]) from per-frame features (and, with the
        pixel-difference stream, the normalised inputs ``x``); antisymmetric."""
        n = ia.shape[0]
        m = self.diff((feats[ib] - feats[ia]).abs())
        if self.pixdiff is not None:
            if x is None:
                raise ValueError("this critic's pixel-difference stream needs the input frames")
            m = m + self.pixdiff((x[ib] - x[ia]).abs())  # symmetric in (a, b), like M|d|
        # Rows [:n] are s(a, b) = P f(a) + Q f(b) + M|d|, rows [n:] are s(b, a) = P f(b) + Q f(a) + M|d|.
        s = self.score(
            torch.cat([p[ia], p[ib]]), torch.cat([q[ib], q[ia]]), torch.cat([m, m]), torch.cat([emb, emb])
        )
        return s[:n] - s[n:]

    def forward(self, xa: torch.Tensor, xb: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        """Logit of P(b shows more progress than a); exactly antisymmetric in (xa, xb)."""
        n = xa.shape[0]
        x = torch.cat([xa, xb])
        feats, p, q = self.features(x)
        ia = torch.arange(n)
        return self.pair_logits(feats, p, q, ia, ia + n, self.task_emb(task_ids), x)


def frame_views(frames: np.ndarray | torch.Tensor) -> int:
    """How many camera views side by side a ``[B, h, w, 3]`` batch holds: ``w // h`` (at least 1, so a
    single non-square camera frame is one view)."""
    h, w = frames.shape[1], frames.shape[2]
    return max(1, w // h)


def to_input(frames: np.ndarray | torch.Tensor, resolution: int, views: Sequence[int] = ()) -> torch.Tensor:
    """uint8 ``[B, h, w, 3]`` of n = ``frame_views`` views side by side -> normalised float
    ``[B, 3, R, R * n]``; ``views`` keeps only those tiles, in that order (then n = len(views))."""
    x = torch.as_tensor(np.asarray(frames) if not isinstance(frames, torch.Tensor) else frames)
    return tiles_input(x.permute(0, 3, 1, 2).float().div_(255.0), resolution, views)


def tiles_input(x: torch.Tensor, resolution: int, views: Sequence[int] = ()) -> torch.Tensor:
    """``to_input`` for float ``[B, 3, h, w]`` frames in [0, 1] (differentiable: what a model that
    predicts frames trains through)."""
    n = max(1, x.shape[3] // x.shape[2])
    tile = x.shape[3] // n
    if views:
        if not all(0 <= v < n for v in views):
            raise ValueError(
                f"views {tuple(views)} out of range for frames of {n} view(s) ({tuple(x.shape)})"
            )
        x = torch.cat([x[..., v * tile : (v + 1) * tile] for v in views], dim=3)
        n = len(views)
    elif x.shape[3] != n * tile:
        x = x[..., : n * tile]  # columns past the last whole view
    if n == 1:
        if x.shape[-2:] != (resolution, resolution):
            x = F.interpolate(
                x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False
            )
    elif x.shape[-2:] != (resolution, resolution * n):
        # Each view is resized on its own (as a batch of tiles): a whole-frame resize would blur
        # neighbouring views into each other at the seams.
        b, c, h, w = x.shape
        x = x.reshape(b, c, h, n, w // n).permute(0, 3, 1, 2, 4).reshape(b * n, c, h, w // n)
        x = F.interpolate(
            x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False
        )
        x = (
            x.reshape(b, n, c, resolution, resolution)
            .permute(0, 2, 3, 1, 4)
            .reshape(b, c, resolution, n * resolution)
        )
    return (x - _MEAN) / _STD
