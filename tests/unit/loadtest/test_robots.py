import pytest

from services.loadtest.robots import PointResult, StepSample


def test_summary_counts_fallbacks_and_failures_and_keeps_a_timeline_in_model_seconds():
    samples = [
        StepSample(10.0, 2.0, robot=0),
        StepSample(10.5, 0.025, True, "world_model_shed", robot=1),
        StepSample(11.0, 0.005, error="RESOURCE_EXHAUSTED", robot=2),
        StepSample(12.0, 2.4, robot=0, selection="partial", speculation="hit"),
    ]
    out = PointResult(3, window_s=4.0, samples=samples).summary(
        time_scale=0.25, budget_s=25.0, max_fallback=0.01
    )
    assert out["steps"] == 3 and out["failed"] == 1 and out["errors"] == {"RESOURCE_EXHAUSTED": 1}
    assert out["fallback_rate"] == pytest.approx(1 / 3, abs=1e-4) and not out["passed"]
    assert out["fallback_reasons"] == {"world_model_shed": 1} and out["selections"] == {"partial": 1}
    assert out["speculation"] == {"hit": 1}
    assert out["speculation_latency_s"] == {"hit": {"min": 9.6, "p50": 9.6, "max": 9.6}}
    assert out["timeline"] == [
        [0, 0.0, 8.0, ""],
        [1, 2.0, 0.1, "world_model_shed"],
        [2, 4.0, 0.02, "RESOURCE_EXHAUSTED"],
        [0, 8.0, 9.6, ""],
    ]
    assert out["steered_steps_per_s"] == pytest.approx(2 / 16)


def test_a_clean_point_passes_and_an_empty_one_does_not():
    ok = PointResult(1, 4.0, [StepSample(0.0, 5.0, robot=0)]).summary(0.25, 25.0, 0.01)
    assert ok["passed"] and ok["p99_s"] == 20.0 and ok["timeline"] == [[0, 0.0, 20.0, ""]]
    empty = PointResult(1, 4.0, []).summary(0.25, 25.0, 0.01)
    assert not empty["passed"] and empty["timeline"] == [] and empty["p50_s"] is None
