import numpy as np
import pytest
import torch

from services.worldmodel.framepred.config import FramePredConfig
from services.worldmodel.framepred.data import downsample
from services.worldmodel.framepred.model import FramePredNet
from services.worldmodel.framepred.sampling import predict, to_model, to_uint8, upsample

from .tiny import TASKS, tiny_config


@pytest.mark.parametrize("objective", ["regression", "flow"])
def test_shapes_and_determinism(objective):
    torch.manual_seed(0)
    cfg = tiny_config(objective=objective, flow_steps=2)
    net = FramePredNet(cfg).eval()
    x0 = torch.rand(3, 3, 16, 32) * 2 - 1
    chunk, state, task = torch.rand(3, 8, 4), torch.randn(3, 6), torch.ones(3, dtype=torch.long)
    a, sa = predict(net, x0, chunk, state, task, generator=torch.Generator().manual_seed(1))
    b, sb = predict(net, x0, chunk, state, task, generator=torch.Generator().manual_seed(1))
    assert a.shape == x0.shape and sa.shape == (3, 2, 6)
    assert torch.equal(a, b) and torch.equal(sa, sb)


def test_actions_change_the_prediction():
    torch.manual_seed(0)
    net = FramePredNet(tiny_config()).eval()
    with torch.no_grad():  # give the untrained net a non-zero output path so actions can show
        net.refine[-1].weight.normal_(0, 0.1)
    x0 = torch.zeros(2, 3, 16, 32)
    chunk = torch.stack([torch.ones(8, 4), -torch.ones(8, 4)])
    out, _ = predict(net, x0, chunk, torch.zeros(2, 6), torch.ones(2, dtype=torch.long))
    assert (out[0] - out[1]).abs().max() > 1e-4


def test_config_round_trip_and_validation(tmp_path):
    cfg = tiny_config(objective="flow")
    cfg.save(tmp_path)
    assert FramePredConfig.load(tmp_path) == cfg
    with pytest.raises(ValueError, match="objective"):
        tiny_config(objective="gan")
    with pytest.raises(ValueError, match="resolution"):
        tiny_config(resolution=12)
    with pytest.raises(ValueError, match="state_steps"):
        tiny_config(state_steps=(9,))
    assert cfg.views == 2 and cfg.tasks == TASKS


def test_views_resize_on_their_own():
    frames = np.zeros((1, 8, 16, 3), np.uint8)
    frames[:, :, 8:] = 255  # right view white, left black
    small = downsample(frames, 4)
    assert small.shape == (1, 4, 8, 3) and small[..., :4, :].max() == 0 and small[..., 4:, :].min() == 255
    big = to_uint8(upsample(to_model(torch.from_numpy(small)), 2, 8)).numpy()
    assert big.shape == (1, 8, 16, 3) and big[..., :8, :].max() == 0 and big[..., 8:, :].min() == 255
    with pytest.raises(ValueError):
        downsample(frames, 3)


def test_steer_samples_is_a_checked_default_of_the_folder(tmp_path):
    from services.worldmodel.factory import steering_defaults

    with pytest.raises(ValueError, match="steer_samples"):
        tiny_config(steer_samples=-1)
    tiny_config(steer_samples=20).save(tmp_path)
    assert steering_defaults("framepred", str(tmp_path)) == {"num_samples": 20}
    assert steering_defaults("framepred", str(tmp_path), given={"num_samples"}) == {}
    assert steering_defaults("sim", str(tmp_path)) == {}
    assert steering_defaults("framepred", str(tmp_path / "missing")) == {}


def test_the_settings_of_every_command_take_the_folders_steer_samples_unless_set(tmp_path):
    from services.common.settings import load_settings
    from services.worldmodel.factory import with_steering_defaults

    tiny_config(steer_samples=20).save(tmp_path)
    wm = {"backend": "framepred", "path": str(tmp_path)}
    settings, own = with_steering_defaults(load_settings(environ={}, overrides={"worldmodel": wm}))
    assert own == {"num_samples": 20} and settings.steering.num_samples == 20
    given = load_settings(environ={}, overrides={"worldmodel": wm, "steering": {"num_samples": 64}})
    settings, own = with_steering_defaults(given)
    assert own == {} and settings.steering.num_samples == 64
    env = load_settings(environ={"ROBOCRITIC_STEERING__NUM_SAMPLES": "48"}, overrides={"worldmodel": wm})
    assert with_steering_defaults(env)[0].steering.num_samples == 48
