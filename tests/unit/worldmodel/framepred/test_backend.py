import numpy as np
import pytest
import torch

from services.common.settings import WorldModelSettings
from services.common.types import Observation
from services.worldmodel.factory import make_worldmodel
from services.worldmodel.framepred.backend import FramePredWorldModel
from services.worldmodel.framepred.checkpoint import save_model
from services.worldmodel.framepred.model import FramePredNet

from .tiny import tiny_config


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    torch.manual_seed(0)
    net = FramePredNet(tiny_config(out_size=32, objective="flow", flow_steps=2))
    with torch.no_grad():
        net.refine[-1].weight.normal_(0, 0.1)
    out = tmp_path_factory.mktemp("framepred")
    save_model(net, out)
    return out


def _obs(frame=None, state=None, task="push-v3", seq=0):
    frame = np.full((32, 64, 3), 90, np.uint8) if frame is None else frame
    return Observation(
        task=task,
        state=np.zeros((2, 6), np.float32) if state is None else state,
        images={"corner+gripperPOV": frame},
        session_id="s",
        seq=seq,
    )


def test_loads_by_config_and_predicts_k_frames(folder):
    wm = make_worldmodel(
        WorldModelSettings(backend="framepred", path=str(folder), camera="corner+gripperPOV")
    )
    assert isinstance(wm, FramePredWorldModel)
    assert wm.observation_fields.images and wm.observation_fields.extras == ()
    meta = wm.metadata()
    assert (meta.horizon, meta.action_dim, meta.state_shape) == (8, 4, (6,))
    assert meta.camera == "corner+gripperPOV" and meta.image_size == 32
    cands = np.random.default_rng(0).uniform(-1, 1, (5, 8, 4)).astype(np.float32)
    frames, states = wm.predict_with_state(_obs(), cands)
    assert frames.shape == (5, 32, 64, 3) and frames.dtype == np.uint8 and states.shape == (5, 2, 6)
    assert np.array_equal(wm.predict(_obs(), cands), frames)  # same step, same noise: reproducible
    assert not np.array_equal(frames[0], frames[1])  # candidates differ through their actions
    # A frame at another size is resized per view (antialiased), not refused.
    assert wm.predict(_obs(frame=np.full((24, 48, 3), 90, np.uint8)), cands).shape == (5, 32, 64, 3)


@pytest.mark.parametrize(
    "obs,field",
    [
        (_obs(task="drawer-open-v3"), "observation.task"),
        (_obs(state=np.zeros((2, 7), np.float32)), "observation.state"),
        (_obs(state=np.full((6,), np.nan, np.float32)), "observation.state"),
        (_obs(frame=np.zeros((32, 32, 3), np.uint8)), "observation.images"),
        (Observation(task="push-v3", state=np.zeros(6, np.float32)), "observation.images"),
    ],
)
def test_bad_observations_name_the_field(folder, obs, field):
    wm = FramePredWorldModel(folder)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        wm.predict(obs, np.zeros((2, 8, 4), np.float32))


def test_bad_candidates_and_camera_are_refused(folder):
    wm = FramePredWorldModel(folder)
    with pytest.raises(ValueError, match="candidates"):
        wm.predict(_obs(), np.zeros((2, 7, 4), np.float32))
    with pytest.raises(ValueError, match="trained on"):
        FramePredWorldModel(folder, camera="corner")


def test_predicts_the_observation_after_execute_steps_from_its_state_head(folder):
    from services.common.capabilities import WorldModelCapabilities

    wm = FramePredWorldModel(folder)
    assert WorldModelCapabilities.of(wm).predicts_observation  # it has a state head
    chunk = np.random.default_rng(1).uniform(-1, 1, (8, 4)).astype(np.float32)
    state = np.stack([np.zeros(6), np.ones(6)]).astype(np.float32)
    obs = _obs(state=state, seq=3)
    pred = wm.predict_observation(obs, chunk, 4)
    _, states = wm.predict_with_state(obs, chunk[None])
    assert pred.seq == 4 and pred.task == obs.task and pred.state.shape == (2, 6)
    np.testing.assert_allclose(pred.state[-1], states[0, 0], rtol=1e-5)  # the head at step 4
    np.testing.assert_allclose(pred.state[0], 1 + (states[0, 0] - 1) * 3 / 4, rtol=1e-5)  # step 3
    assert pred.images["corner+gripperPOV"].shape == (32, 64, 3)  # the frame it reads, predicted too
    with pytest.raises(ValueError, match="state head predicts steps"):
        wm.predict_observation(obs, chunk, 5)


def test_the_committed_model_loads_by_default_predicts_and_declares_its_steering():
    from services.worldmodel.factory import steering_defaults

    wm = make_worldmodel(WorldModelSettings(backend="framepred", camera="corner+gripperPOV"))
    cfg = wm.cfg
    frame = np.random.default_rng(0).integers(0, 255, (128, 256, 3)).astype(np.uint8)
    obs = Observation(
        task=cfg.tasks[0],
        state=np.zeros((2, cfg.state_dim), np.float32),
        images={cfg.camera: frame},
        session_id="s",
        seq=0,
    )
    chunks = np.random.default_rng(1).uniform(-1, 1, (3, cfg.horizon, cfg.action_dim)).astype(np.float32)
    frames = wm.predict(obs, chunks)
    assert frames.shape == (3, *wm.frame_shape) and frames.dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).max() > 0  # actions matter
    n = steering_defaults("framepred", "")["num_samples"]
    assert cfg.steer_samples == n and 5 <= n <= 100
