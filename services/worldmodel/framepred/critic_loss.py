"""Critic distillation: train the frame predictor so the frozen critic answers on its predicted frames as
it answers on the real ones.

Steering reads a world model only through the critic's pairwise answers on the K candidates' predicted
frames. Pixel losses spend the model's capacity evenly on what the critic ignores and blur what it reads
(the gripper, the object), so two candidates with different outcomes come out alike and the vote picks
at random. Here the batches are whole re-plan groups (the K candidates of one state) and, per pair of a
group, the critic's logit on the two predicted frames is pulled towards its logit on the two real
frames (a soft-label cross-entropy): the simulator world model's answers, which steer at the oracle's
level, are the target. An optional feature term matches the critic encoder's maps of predicted and real
frames. Only compact critics (and ensembles of them) have a differentiable net to train through.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from services.critic.models.compact import CompactCritic
from services.critic.models.compact_net import CompactNet, tiles_input
from services.critic.models.ensemble import EnsembleCritic
from services.critic.models.ensemble import load as load_critic
from services.worldmodel.framepred.sampling import upsample


class CriticTeacher:
    """The frozen members of a compact critic (or ensemble) and the map from the frame predictor's task
    indices to theirs."""

    def __init__(self, path: str | Path, tasks: Sequence[str], views: int, out_size: int) -> None:
        critic = load_critic(path)
        members = critic.members if isinstance(critic, EnsembleCritic) else [critic]
        self.nets: list[CompactNet] = []
        for m in members:
            if not isinstance(m, CompactCritic):
                raise ValueError(f"critic {path}: distillation needs compact critics, got {type(m).__name__}")
            if m.config.frame_views != views:
                raise ValueError(
                    f"critic {path} reads {m.config.frame_views}-view frames, the frame predictor {views}"
                )
            m.net.requires_grad_(False)
            self.nets.append(m.net.eval())
        first = members[0]
        assert isinstance(first, CompactCritic)
        # Index 0 (unknown) stays 0; each member shares the first's vocabulary (an ensemble's rule).
        self.task_map = torch.tensor([0] + [first.task_id(t) for t in tasks], dtype=torch.long)
        self.views, self.out_size = views, out_size
        self.path = str(path)

    def _inputs(self, net: CompactNet, x_model: torch.Tensor) -> torch.Tensor:
        """Model-space frames ``[B, 3, R, nR]`` in [-1, 1] -> the member's input, the way serving gets
        there (upsampled to the size the critic is sent, then the critic's own resize)."""
        x = (upsample(x_model.clamp(-1, 1), self.views, self.out_size) + 1.0) / 2.0
        return tiles_input(x, net.cfg.resolution, net.cfg.views)

    def pair_logits(
        self, frames: torch.Tensor, task: torch.Tensor, ia: torch.Tensor, ib: torch.Tensor
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per member: logits of P(frame ib better than frame ia) ``[P]``, and the encoder maps ``[B, ...]``."""
        emb_ids = self.task_map[task[ia]]
        logits, maps = [], []
        for net in self.nets:
            x = self._inputs(net, frames)
            feats, p, q = net.features(x)
            logits.append(net.pair_logits(feats, p, q, ia, ib, net.task_emb(emb_ids), x))
            maps.append(feats)
        return logits, maps


def _kl(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(teacher)
    return F.binary_cross_entropy_with_logits(student, p) - F.binary_cross_entropy_with_logits(teacher, p)


def group_pairs(group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (i, j), i < j, of batch rows in one group."""
    same = (group[:, None] == group[None, :]).triu(diagonal=1)
    ia, ib = same.nonzero(as_tuple=True)
    return ia, ib


def distillation(
    teacher: CriticTeacher,
    pred: torch.Tensor,
    real: torch.Tensor,
    task: torch.Tensor,
    group: torch.Tensor,
    feature_weight: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(pair loss, feature loss) of predicted vs real frames of the batch; zero pair loss when no two
    rows share a group."""
    ia, ib = group_pairs(group)
    if len(ia) == 0 and feature_weight == 0.0:
        zero = pred.sum() * 0.0
        return zero, zero
    with torch.no_grad():
        target, real_maps = teacher.pair_logits(real, task, ia, ib)
    student, pred_maps = teacher.pair_logits(pred, task, ia, ib)
    # KL(teacher || student) per pair: the cross-entropy less the teacher's own entropy, so the term is 0
    # exactly when the answers agree (same gradient as the cross-entropy).
    pair = (
        torch.stack([_kl(s, t) for s, t in zip(student, target, strict=True)]).mean()
        if len(ia)
        else pred.sum() * 0.0
    )
    feat = torch.stack([((p - r) ** 2).mean() for p, r in zip(pred_maps, real_maps, strict=True)]).mean()
    return pair, feature_weight * feat


def group_batch_indices(groups: np.ndarray, batch: int, seed: int, step: int) -> np.ndarray:
    """Whole groups, shuffled per epoch as a function of (seed, step) only (exact resume), filled up to
    about ``batch`` rows."""
    uniq, inverse = np.unique(groups, return_inverse=True)
    per_group = len(groups) / max(1, len(uniq))
    take = max(1, int(round(batch / per_group)))
    per_epoch = max(1, len(uniq) // take)
    epoch, k = divmod(step, per_epoch)
    chosen = np.random.default_rng([seed, epoch, 1]).permutation(len(uniq))[k * take : (k + 1) * take]
    return np.flatnonzero(np.isin(inverse, chosen))
