"""ConditionalUnet1D / DiffusionPolicyNet: shapes, conditioning paths, size of the default."""

import pytest
import torch

from services.policy.diffusion.config import PolicyConfig, SchedulerConfig, UnetConfig
from services.policy.diffusion.model import ConditionalUnet1D, DiffusionPolicyNet, count_parameters

SMALL = UnetConfig(down_dims=(16, 32, 64), step_embed_dim=16, task_embed_dim=8)


@pytest.mark.parametrize("down_dims,horizon", [((16, 32), 32), ((16, 32, 64), 32), ((16, 32, 64), 16)])
def test_unet_output_shape(down_dims, horizon):
    torch.manual_seed(0)
    unet = ConditionalUnet1D(4, 10, UnetConfig(down_dims=down_dims, step_embed_dim=16))
    x = torch.randn(3, horizon, 4)
    y = unet(x, torch.tensor([0, 50, 99]), torch.randn(3, 10))
    assert y.shape == x.shape and y.dtype == torch.float32
    assert unet(x, torch.tensor(7), torch.randn(3, 10)).shape == x.shape  # scalar timestep broadcasts


def test_film_condition_changes_output():
    torch.manual_seed(0)
    unet = ConditionalUnet1D(4, 10, SMALL).eval()
    x, t = torch.randn(2, 32, 4), torch.tensor([10, 10])
    c = torch.randn(1, 10).expand(2, 10)
    with torch.no_grad():
        same = unet(x[:1].expand(2, -1, -1), t, c)
        torch.testing.assert_close(same[0], same[1])
        base = unet(x, t, c)
        moved = unet(x, t, c + torch.randn(2, 10))
        assert (base - moved).abs().mean() > 1e-3
        # The condition's only way in is the FiLM encoders: without them it must not matter.
        for m in unet.modules():
            if hasattr(m, "cond_encoder"):
                m.cond_encoder[1].weight.zero_()
        torch.testing.assert_close(unet(x, t, c), unet(x, t, c + torch.randn(2, 10)))


def test_film_predicts_scale_and_bias_per_channel():
    unet = ConditionalUnet1D(4, 10, SMALL)
    blocks = [m for m in unet.modules() if hasattr(m, "cond_encoder")]
    assert len(blocks) == 2 * 3 + 2 + 2 * 2  # down levels, mid, up levels
    for b in blocks:
        assert b.cond_encoder[1].out_features == 2 * b.c_out


def test_timestep_and_task_change_output():
    torch.manual_seed(0)
    cfg = PolicyConfig(tasks=("a", "b"), state_dim=5, unet=SMALL)
    net = DiffusionPolicyNet(cfg).eval()
    x, s = torch.randn(1, 32, 4), torch.randn(1, 2, 5)
    with torch.no_grad():
        y_a = net(x, torch.tensor([5]), s, torch.tensor([0]))
        y_b = net(x, torch.tensor([5]), s, torch.tensor([1]))
        y_t = net(x, torch.tensor([80]), s, torch.tensor([0]))
    assert (y_a - y_b).abs().mean() > 1e-3
    assert (y_a - y_t).abs().mean() > 1e-3
    assert cfg.global_cond_dim == 2 * 5 + 8


def test_default_is_cpu_sized():
    cfg = PolicyConfig(tasks=tuple(f"t{i}" for i in range(5)))
    n = count_parameters(DiffusionPolicyNet(cfg))
    assert n == 1_306_052  # documented in UnetConfig; update both together
    assert cfg.horizon == 32 and cfg.n_obs_steps == 2 and cfg.state_dim == 39 and cfg.action_dim == 4


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError):
        PolicyConfig(tasks=("a",), horizon=30, unet=UnetConfig(down_dims=(16, 32, 64)))  # 30 % 4 != 0
    with pytest.raises(ValueError):
        PolicyConfig(tasks=("a", "a"))
    with pytest.raises(ValueError):
        UnetConfig(down_dims=(12, 24))  # not divisible by 8 groups
    with pytest.raises(ValueError):
        SchedulerConfig(inference="euler")
    cfg = PolicyConfig(tasks=("x", "y"), state_dim=7, unet=SMALL, scheduler=SchedulerConfig(inference="ddim"))
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError):
        PolicyConfig.from_dict({**cfg.to_dict(), "surprise": 1})
