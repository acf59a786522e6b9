"""The cost model: the paper's figures, the ideal capacity bound, validation naming the field."""

from __future__ import annotations

import math

import pytest

from services.loadtest.costmodel import PRESETS, CostModel, preset


def test_paper_defaults_and_lone_step():
    cm = preset("paper-a100")
    assert (cm.gpus, cm.video_gpu_s, cm.critic_batch_s, cm.gpus_per_video) == (8, 25.0, 1.0, 1)
    # five videos, one per GPU, one wave: 0.05 policy + 25 video + 1 critic
    assert cm.world_model_s(5) == 25.0
    assert cm.lone_step_s(5) == pytest.approx(26.05)
    ideal = cm.ideal(25.0, 5)
    assert ideal["robots"] == 0 and ideal["limited_by"] == "lone step over budget"
    assert cm.ideal(30.0, 5)["robots"] == math.floor(8 * (30 + 1.6) / (5 * 25))  # the GPU bound: 2


def test_ideal_is_the_tightest_throughput_bound():
    cm = preset("distilled-a100")
    ideal = cm.ideal(25.0, 5)
    assert ideal["limited_by"] == "world_model"
    assert ideal["bounds"]["world_model"] == pytest.approx(8 * 26.6 / (5 * 6.25))
    assert ideal["robots"] == 6
    # a slow critic becomes the limit
    slow = cm.with_(critic_batch_s=6.0, critic_per_step_s=6.0, critic_max_batch=1)
    assert slow.ideal(25.0, 5)["limited_by"] == "critic"
    assert slow.ideal(25.0, 5)["robots"] == math.floor(26.6 / 6.0)


def test_skipped_steps_shorten_the_cycle_so_they_add_few_robots():
    """Closed-loop robots: a skipped step brings its robot back after think_s, so a 30% skip share lifts
    the video bound by 0.3 x 1.6 / 0.7 s of cycle (+2.6% on paper-h100), not by 1 / 0.7 (+43%)."""
    cm = preset("paper-h100")
    off, on = cm.ideal(25.0, 5), cm.ideal(25.0, 5, skip_share=0.3)
    x = 8 / (5 * cm.video_s)
    assert off["bounds"]["world_model"] == pytest.approx(x * 26.6)
    assert on["bounds"]["world_model"] == pytest.approx(x * (26.6 + 0.3 * 1.6 / 0.7))
    assert on["bounds"]["world_model"] / off["bounds"]["world_model"] == pytest.approx(1.026, abs=1e-3)
    assert (off["robots"], on["robots"], on["skip_share"]) == (4, 4, 0.3)
    # the policy runs on every step: its bound falls with the mean cycle
    assert on["bounds"]["policy"] < off["bounds"]["policy"]
    with pytest.raises(ValueError, match="skip_share"):
        cm.ideal(25.0, 5, skip_share=1.0)


def test_sequence_parallel_splits_a_video_across_slots():
    cm = PRESETS["paper-a100-sp8"]
    assert cm.video_s == pytest.approx(25 / (8 * 0.85))
    assert cm.world_model_s(5) == pytest.approx(5 * cm.video_s)  # one video per wave on the whole node
    two = CostModel(gpus_per_video=2, parallel_efficiency=1.0)
    assert two.world_model_s(5) == pytest.approx(2 * 12.5)  # 4 per wave -> 2 waves


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("gpus", 0, "'gpus': must be > 0"),
        ("video_gpu_s", float("nan"), "'video_gpu_s': must be a finite number"),
        ("think_s", -1.0, "'think_s': must be >= 0"),
        ("gpus_per_video", 9, "'gpus_per_video': 9 exceeds gpus=8"),
        ("parallel_efficiency", 1.5, "'parallel_efficiency': must be <= 1"),
        ("critic_max_batch", 2.5, "'critic_max_batch': must be an integer"),
        ("time_scale", True, "'time_scale': must be a finite number"),
    ],
)
def test_bad_fields_are_named(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        CostModel().with_(**{field: value})


def test_files_round_trip_and_unknown_fields(tmp_path):
    cm = preset("paper-h100").with_(time_scale=0.1)
    assert CostModel.load(cm.write(tmp_path / "c.json")) == cm
    assert CostModel.load("") == CostModel() and CostModel.load(tmp_path) == CostModel()
    with pytest.raises(ValueError, match="unknown cost model field"):
        CostModel.from_dict({"gpu": 8})
    with pytest.raises(FileNotFoundError):
        CostModel.load(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="--preset: unknown cost model 'nope'"):
        preset("nope")


def test_reduced_tournaments_free_videos_where_skips_only_shorten_cycles():
    """A reduced step holds its robot like a full one but costs trigger_k videos instead of K: half the
    steps at 2 of 5 lift the video bound by 5 / 3.5 (paper-h100: 4 -> 6 robots)."""
    cm = preset("paper-h100")
    off, on = cm.ideal(25.0, 5), cm.ideal(25.0, 5, reduced_share=0.5, reduced_k=2)
    assert on["bounds"]["world_model"] / off["bounds"]["world_model"] == pytest.approx(5 / 3.5)
    assert on["bounds"]["critic"] / off["bounds"]["critic"] == pytest.approx(20 / (0.5 * 20 + 0.5 * 2))
    assert (off["robots"], on["robots"], on["reduced_share"], on["reduced_k"]) == (4, 6, 0.5, 2)
    assert cm.ideal(25.0, 5, reduced_share=0.5, reduced_k=5)["robots"] == 4  # trigger_k = K: no saving
    both = cm.ideal(25.0, 5, skip_share=0.2, reduced_share=0.3, reduced_k=2)
    x = 8 / (5 * cm.video_s) * (26.6 + 0.2 * 1.6 / 0.8)
    assert both["bounds"]["world_model"] == pytest.approx(x / ((0.5 * 5 + 0.3 * 2) / (0.8 * 5)))
    for bad in (dict(reduced_share=0.9, skip_share=0.2, reduced_k=2), dict(reduced_share=0.2, reduced_k=6)):
        with pytest.raises(ValueError, match="reduced_share"):
            cm.ideal(25.0, 5, **bad)
