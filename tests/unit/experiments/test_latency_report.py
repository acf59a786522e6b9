import pytest

from services.experiments.latency_report import arm_summary
from services.experiments.runner import EpisodeResult


def _ep(task: str, success: bool, spreads: list[float], skipped: int) -> EpisodeResult:
    return EpisodeResult(
        task, 3, 1, "remote", success, 10, None, len(spreads), 0,
        step_ms=[100.0] * len(spreads), skipped=skipped, fps_spread=spreads,
    )  # fmt: skip


def test_arm_summary_breaks_figures_down_by_task_and_keeps_each_episodes_spreads():
    a = arm_summary(
        [
            _ep("push-v3", True, [1.0, 2.0, 3.0], 1),
            _ep("push-v3", False, [4.0, 5.0], 0),
            _ep("hammer-v3", True, [6.0, 7.0, 8.0, 9.0], 2),
        ]
    )
    assert a["episodes"] == 3 and a["wm_calls_per_episode"] == pytest.approx((9 - 3) / 3)
    push, hammer = a["tasks"]["push-v3"], a["tasks"]["hammer-v3"]
    assert push["episodes"] == 2 and push["success"] == 0.5 and push["wm_calls_per_episode"] == 2.0
    assert push["skipped_rate"] == pytest.approx(1 / 5) and push["fps_spread"]["n"] == 5
    assert (
        hammer["success"] == 1.0 and hammer["wm_calls_per_episode"] == 2.0 and hammer["skipped_rate"] == 0.5
    )
    assert hammer["fps_spread"]["p50"] == pytest.approx(7.5)
    rows = a["per_episode"]
    assert [r["task"] for r in rows] == ["push-v3", "push-v3", "hammer-v3"]
    assert rows[0] == {
        "task": "push-v3", "ic": 3, "seed": 1, "success": True, "replans": 3, "skipped": 1,
        "fps_spread": [1.0, 2.0, 3.0],
    }  # fmt: skip
