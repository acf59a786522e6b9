import json

import numpy as np
import pytest
import torch

from services.critic.models.compact import CompactCritic
from services.worldmodel.framepred.critic_loss import (
    CriticTeacher,
    distillation,
    group_batch_indices,
    group_pairs,
)
from services.worldmodel.framepred.model import FramePredNet
from services.worldmodel.framepred.sampling import to_model
from services.worldmodel.framepred.training import LOG_FILE, Trainer, fit_normalisers

from .tiny import SIZE, TASKS, samples, tiny_config, tiny_critic, tiny_options


@pytest.fixture
def critic_path(tmp_path):
    return tiny_critic(tmp_path / "critic")


def test_group_batches_are_whole_groups_and_a_function_of_the_step():
    groups = np.repeat(np.arange(40), 5)[np.random.default_rng(0).permutation(200)]
    a = group_batch_indices(groups, 16, seed=1, step=7)
    assert len(a) in (15, 20)
    for g in np.unique(groups[a]):
        assert set(np.flatnonzero(groups == g)) <= set(a.tolist())
    assert np.array_equal(a, group_batch_indices(groups, 16, seed=1, step=7))
    assert not np.array_equal(a, group_batch_indices(groups, 16, seed=1, step=8))
    epoch = np.concatenate([group_batch_indices(groups, 16, seed=1, step=s) for s in range(13)])
    assert len(np.unique(epoch)) == len(epoch)  # one epoch sees each row once


def test_group_pairs_pairs_rows_of_one_group_once():
    ia, ib = group_pairs(torch.tensor([0, 0, 1, 0, 1, 2]))
    assert sorted(zip(ia.tolist(), ib.tolist(), strict=True)) == [(0, 1), (0, 3), (1, 3), (2, 4)]


def test_task_map_goes_by_name(critic_path):
    teacher = CriticTeacher(critic_path, TASKS, views=2, out_size=SIZE)
    # The frame predictor's 1 = push-v3 is the critic's 2; unknown stays unknown.
    assert teacher.task_map.tolist() == [0, 2, 1]


def test_distillation_vanishes_at_the_real_frames_and_pulls_elsewhere(critic_path):
    teacher = CriticTeacher(critic_path, TASKS, views=2, out_size=SIZE)
    data = samples(8, groups_of=4)
    real = to_model(torch.from_numpy(data.frames1))
    task, group = torch.from_numpy(data.task), torch.from_numpy(data.group)
    at_real = real.clone().requires_grad_(True)
    pair, _ = distillation(teacher, at_real, real, task, group)
    (g,) = torch.autograd.grad(pair, at_real)
    assert float(g.abs().max()) < 1e-6 and abs(float(pair.detach())) < 1e-6  # KL at its minimum, 0
    off = to_model(torch.from_numpy(data.frames0)).requires_grad_(True)
    pair, feat = distillation(teacher, off, real, task, group, feature_weight=1.0)
    (g,) = torch.autograd.grad(pair + feat, off)
    assert float(g.abs().max()) > 1e-6 and float(feat.detach()) > 0
    for net in teacher.nets:  # the critic stays frozen
        assert all(not p.requires_grad for p in net.parameters())


def test_refuses_a_critic_of_another_view_count(tmp_path):
    one = CompactCritic.create(
        TASKS, resolution=SIZE, widths=(8,), strides=(4,), head_width=8, task_dim=4, norm_groups=4
    )
    path = one.save(tmp_path / "one")
    with pytest.raises(ValueError, match="1-view"):
        CriticTeacher(path, TASKS, views=2, out_size=SIZE)


def test_following_the_gradient_makes_the_critic_answer_as_on_the_real_frames(critic_path):
    teacher = CriticTeacher(critic_path, TASKS, views=2, out_size=SIZE)
    data = samples(8, groups_of=4)
    real = to_model(torch.from_numpy(data.frames1))
    task, group = torch.from_numpy(data.task), torch.from_numpy(data.group)
    noise = torch.randn(real.shape, generator=torch.Generator().manual_seed(0))
    frames = (real + 0.8 * noise).clamp(-1, 1).requires_grad_(True)
    optim = torch.optim.Adam([frames], lr=0.02)
    first = None
    for _ in range(60):
        pair, _ = distillation(teacher, frames, real, task, group)
        first = float(pair.detach()) if first is None else first
        optim.zero_grad()
        pair.backward()
        optim.step()
    assert first > 0.01 and float(pair.detach()) < 0.2 * first


def test_training_with_a_critic_logs_its_terms_and_keeps_the_best_by_agreement(tmp_path, critic_path):
    torch.manual_seed(0)
    train, val = samples(32, seed=0, groups_of=4), samples(16, seed=1, groups_of=4)
    net = FramePredNet(tiny_config(critic_weight=1.0, critic_feature_weight=0.1))
    fit_normalisers(net, train)
    opt = tiny_options(steps=20, batch_size=8, eval_every=10, save_every=40)
    teacher = CriticTeacher(critic_path, TASKS, views=2, out_size=SIZE)
    trainer = Trainer(net, train, val, tmp_path, opt, teacher)
    trainer.run(progress=False)
    rows = [json.loads(line) for line in (tmp_path / LOG_FILE).read_text().splitlines()]
    assert all("critic" in r and "critic_feat" in r for r in rows if "loss" in r)
    agree = [r["val_critic_agree"] for r in rows if "val_critic_agree" in r]
    assert len(agree) == 3 and all(0.0 <= a <= 1.0 for a in agree)
    assert trainer.best == -max(agree)
    assert (tmp_path / "model.safetensors").is_file()
