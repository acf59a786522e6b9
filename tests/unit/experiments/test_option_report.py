import pytest

from services.experiments.option_report import option_summary, parse_arm_set
from services.experiments.runner import EpisodeResult


def _ep(replans, skipped, spreads, margins, jerk, partial=0, kept=0, reduced=0, predicted=0):
    return EpisodeResult(
        task="t",
        ic=100,
        seed=0,
        selector="critic",
        success=True,
        length=10,
        first_success=None,
        replans=replans,
        fallbacks=0,
        seam_jerk=jerk,
        skipped=skipped,
        partial=partial,
        reduced=reduced,
        predicted=predicted,
        kept_base=kept,
        fps_spread=spreads,
        switch_margin=margins,
    )


def test_the_summary_counts_world_model_calls_and_reports_the_spreads():
    eps = [
        _ep(4, 1, [0.1, 1.0, 2.0, 3.0], [0.0, 0.1, 0.2, 0.3], 0.5, partial=1),
        _ep(2, 2, [0.05, 0.06], [0.0, 0.0], None, kept=1),
    ]
    s = option_summary(eps)
    assert s["wm_calls_per_episode"] == pytest.approx((6 - 3) / 2) and s["skipped_rate"] == pytest.approx(
        3 / 6
    )
    assert s["seam_jerk"] == 0.5 and (s["partial"], s["kept_base"]) == (1, 1)
    assert (
        s["fps_spread"]["n"] == 6 and s["fps_spread"]["p10"] < s["fps_spread"]["p50"] < s["fps_spread"]["p90"]
    )
    # a reduced step still calls the world model, for fewer candidates
    r = option_summary([_ep(4, 1, [1.0] * 4, [0.0] * 4, None, reduced=2, predicted=5 + 2 + 2)])
    assert r["wm_calls_per_episode"] == 3 and r["wm_candidates_per_episode"] == 9 and r["reduced"] == 2
    base = option_summary([_ep(3, 0, [], [], 0.9)])  # no steering step: no world model, no spreads
    assert base["wm_calls_per_episode"] is None and base["fps_spread"] is None and base["seam_jerk"] == 0.9
    assert base["wm_candidates_per_episode"] is None


def test_arm_options_parse_to_typed_values_and_refuse_unknown_arms_or_keys():
    got = parse_arm_set(
        ["trig.skip_spread=0.5", "trig.anytime=true", "seam.seam=tiebreak", "trig.num_samples=20"],
        ["trig", "seam"],
    )
    assert got == {
        "trig": {"skip_spread": 0.5, "anytime": True, "num_samples": 20},
        "seam": {"seam": "tiebreak"},
    }
    for bad, words in [
        ("trig.skip_spread", "NAME.KEY=VALUE"),
        ("nope.seam=off", "no arm"),
        ("trig.colour=1", "not one of"),
        ("seam.seam=smooth", "seam must be"),
    ]:
        with pytest.raises(ValueError, match=words):
            parse_arm_set([bad], ["trig", "seam"])


def test_a_remote_base_arm_whose_spreads_are_all_zero_counts_no_world_model_calls():
    from services.experiments.option_report import option_summary
    from services.experiments.runner import EpisodeResult

    base = EpisodeResult("push-v3", 0, 0, "remote", True, 10, None, 2, 0, fps_spread=[0.0, 0.0])
    assert option_summary([base])["wm_calls_per_episode"] is None
    steered = EpisodeResult("push-v3", 0, 0, "remote", True, 10, None, 2, 0, fps_spread=[0.0, 1.5])
    assert option_summary([steered])["wm_calls_per_episode"] == 2
