import json

import numpy as np
import pytest
import torch

from services.worldmodel.framepred.checkpoint import load_model
from services.worldmodel.framepred.model import FramePredNet
from services.worldmodel.framepred.training import LOG_FILE, Trainer, fit_normalisers, validate

from .tiny import samples, tiny_config, tiny_options


def _trainer(out, steps=60, objective="regression", **kw):
    torch.manual_seed(0)
    train, val = samples(64, seed=0), samples(16, seed=1)
    net = FramePredNet(tiny_config(objective=objective, flow_steps=2))
    fit_normalisers(net, train)
    opt = tiny_options(steps=steps, **kw)
    return Trainer(net, train, val, out, opt), val


@pytest.mark.parametrize("objective", ["regression", "flow"])
def test_both_objectives_learn_the_action_dependent_change(tmp_path, objective):
    trainer, val = _trainer(tmp_path, steps=120, objective=objective)
    before = validate(trainer.ema, val, 16)
    trainer.run(progress=False)
    after = validate(load_model(tmp_path), val, 16)
    # Flow learns slower from noise in this budget (measured: 0.087 vs copy 0.092 at 120 steps, 0.075 at
    # 300); regression halves its error. Both must beat copying the current frame.
    assert after["val_mse"] < (0.5 if objective == "regression" else 1.0) * before["val_mse"]
    assert after["val_mse"] < after["val_copy_mse"]
    assert after["val_state_mse"] < before["val_state_mse"]
    rows = [json.loads(line) for line in (tmp_path / LOG_FILE).read_text().splitlines()]
    assert rows[-1]["final"] and any("val_mse" in r for r in rows[:-1])


def test_resume_equals_an_uninterrupted_run(tmp_path):
    straight, _ = _trainer(tmp_path / "a", steps=20, objective="flow")
    straight.run(progress=False)
    first, _ = _trainer(tmp_path / "b", steps=20, objective="flow")
    first.run(stop_after=10, progress=False)
    resumed, _ = _trainer(tmp_path / "b", steps=20, objective="flow")
    assert resumed.load_state() and resumed.step == 10
    resumed.run(progress=False)
    for (k, a), (_, b) in zip(
        straight.net.state_dict().items(), resumed.net.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    for a, b in zip(straight.ema.parameters(), resumed.ema.parameters(), strict=True):
        assert torch.equal(a, b)


def test_normalisers_are_saved_with_the_weights(tmp_path):
    trainer, _ = _trainer(tmp_path, steps=10)
    trainer.run(progress=False)
    net = load_model(tmp_path)
    assert np.allclose(net.state_mean.numpy(), samples(64).state0.mean(0), atol=1e-5)
    assert float(net.delta_std.min()) > 0
