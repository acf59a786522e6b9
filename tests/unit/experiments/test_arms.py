"""Arm specs of ``robocritic eval steering`` (services/experiments/arms.py)."""

import pytest


def test_arms_parse_with_their_world_model_and_robot():
    from services.experiments.arms import Arm, parse_arm, parse_worldmodel

    name, arm = parse_arm("learned=services/assets/critic@framepred:data/wm")
    assert name == "learned" and arm == Arm("services/assets/critic", "framepred", "data/wm")
    assert arm.robot == "pixels" and Arm("c", "sim").robot == "full"
    assert parse_worldmodel("sim") == ("sim", "")
    for bad in ("learned", "learned=c", "=c@sim", "x=c@"):
        with pytest.raises(ValueError):
            parse_arm(bad)


def test_a_learned_world_models_steer_samples_apply_to_its_arms_below_explicit_options(tmp_path):
    from services.experiments.arms import Arm, with_model_defaults
    from services.worldmodel.framepred.config import FramePredConfig

    FramePredConfig(tasks=("push-v3",), steer_samples=20).save(tmp_path / "wm")
    FramePredConfig(tasks=("push-v3",)).save(tmp_path / "plain")
    arms = {
        "learned": Arm("c", "framepred", str(tmp_path / "wm")),
        "pinned": Arm("c", "framepred", str(tmp_path / "wm")),
        "plain": Arm("c", "framepred", str(tmp_path / "plain")),
        "sim": Arm("c", "sim"),
    }
    opts = with_model_defaults(arms, {"pinned": {"num_samples": 100, "seam": "tiebreak"}}, given=set())
    assert opts["learned"] == {"num_samples": 20}
    assert opts["pinned"] == {"num_samples": 100, "seam": "tiebreak"}  # --arm-set wins
    assert opts["plain"] == {} and opts["sim"] == {}
    # steering.num_samples given in the settings (config, environment, --set): the model's stays unused.
    assert with_model_defaults(arms, {}, given={"num_samples"})["learned"] == {}
