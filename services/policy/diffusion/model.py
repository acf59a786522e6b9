"""Conditional 1-D temporal U-Net (Chi et al. 2023, "ConditionalUnet1D") plus a task embedding.

The network denoises an action chunk ``[B, H, D]``. Convolutions run along time, so actions are moved
to channels-first ``[B, D, H]`` inside. The global condition (diffusion-step embedding, flattened state
history, task embedding) enters every residual block through FiLM: a per-channel scale and bias.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from services.policy.diffusion.config import PolicyConfig, UnetConfig


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"step embedding dim must be even and >= 4, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish; 'same' padding keeps the horizon length."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale and bias from the condition) modulates the first one's output."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [Conv1dBlock(c_in, c_out, kernel_size, n_groups), Conv1dBlock(c_out, c_out, kernel_size, n_groups)]
        )
        self.c_out = c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        film = self.cond_encoder(cond).unsqueeze(-1)  # [B, 2C, 1]: broadcast over time
        scale, bias = film[:, : self.c_out], film[:, self.c_out :]
        out = scale * out + bias
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class _Level(nn.Module):
    """One U-Net level: two conditional residual blocks, then a resampling layer (or identity)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, cfg: UnetConfig, resample: nn.Module) -> None:
        super().__init__()
        self.res1 = ConditionalResidualBlock1D(c_in, c_out, cond_dim, cfg.kernel_size, cfg.n_groups)
        self.res2 = ConditionalResidualBlock1D(c_out, c_out, cond_dim, cfg.kernel_size, cfg.n_groups)
        self.resample = resample

    def features(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.res2(self.res1(x, cond), cond)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s U-Net: down path (2 res blocks + stride-2 conv per level, none after the last),
    2 mid blocks, up path concatenating the skip of the same level, final conv back to ``input_dim``."""

    def __init__(self, input_dim: int, global_cond_dim: int, cfg: UnetConfig) -> None:
        super().__init__()
        k, g, dsed = cfg.kernel_size, cfg.n_groups, cfg.step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cond_dim = dsed + global_cond_dim
        dims = [input_dim, *cfg.down_dims]
        in_out = list(zip(dims[:-1], dims[1:], strict=True))

        self.down = nn.ModuleList(
            _Level(c_in, c_out, cond_dim, cfg,
                   nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if i < len(in_out) - 1 else nn.Identity())
            for i, (c_in, c_out) in enumerate(in_out)
        )
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, cond_dim, k, g), ConditionalResidualBlock1D(mid, mid, cond_dim, k, g)]
        )
        # As in Chi et al., every up level upsamples, so the up path has one level fewer than the down
        # path and the full-resolution skip is never concatenated; kept to match their architecture.
        self.up = nn.ModuleList(
            _Level(2 * c_out, c_in, cond_dim, cfg, nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1))
            for c_in, c_out in reversed(in_out[1:])
        )
        start = cfg.down_dims[0]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, input_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """sample [B, H, D], timestep [B] (or scalar), global_cond [B, G] -> prediction [B, H, D]."""
        x = sample.transpose(1, 2)
        if timestep.dim() == 0:
            timestep = timestep.expand(x.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        skips = []
        level: _Level
        for level in self.down:  # type: ignore[assignment]
            x = level.features(x, cond)
            skips.append(x)
            x = level.resample(x)
        for res in self.mid:
            x = res(x, cond)
        for level in self.up:  # type: ignore[assignment]
            x = level.features(torch.cat([x, skips.pop()], dim=1), cond)
            x = level.resample(x)
        return self.final_conv(x).transpose(1, 2)


class DiffusionPolicyNet(nn.Module):
    """Noise-prediction network of the multi-task policy: U-Net conditioned on [state history, task]."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.task_embedding = nn.Embedding(len(cfg.tasks), cfg.unet.task_embed_dim)
        self.unet = ConditionalUnet1D(cfg.action_dim, cfg.global_cond_dim, cfg.unet)

    def global_cond(self, state_hist: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        """state_hist [B, T_obs, S] (normalised), task_ids [B] long -> [B, T_obs*S + E]."""
        return torch.cat([state_hist.flatten(1), self.task_embedding(task_ids)], dim=-1)

    def forward(
        self, noisy_actions: torch.Tensor, timestep: torch.Tensor, state_hist: torch.Tensor, task_ids: torch.Tensor
    ) -> torch.Tensor:
        return self.unet(noisy_actions, timestep, self.global_cond(state_hist, task_ids))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
