import pytest

from services.orchestrator.pacing import Pacer


def test_a_fast_step_is_held_to_the_recent_mean_and_a_slow_one_not_at_all():
    p = Pacer(window=4)
    assert p.hold_s(10.0, limit_s=100.0) == 0.0  # the first step is the mean
    assert p.hold_s(20.0, limit_s=100.0) == 0.0  # slower than the mean: never sped up, never held
    assert p.hold_s(3.0, limit_s=100.0) == pytest.approx(11.0 - 3.0)  # mean of 10, 20, 3
    assert len(p) == 3


def test_the_hold_never_passes_the_limit_and_old_steps_leave_the_window():
    p = Pacer(window=2)
    p.hold_s(20.0, limit_s=100.0)
    assert p.hold_s(10.0, limit_s=1.5) == 1.5  # the deadline leaves 1.5 s: held that long, no longer
    assert p.hold_s(10.0, limit_s=100.0) == 0.0  # 20 has left the 2-step window: mean 10
    assert p.hold_s(4.0, limit_s=-1.0) == 0.0  # already past the deadline: answer at once


@pytest.mark.parametrize("window", [0, -3, 2.5, True, "8"])
def test_a_bad_window_is_refused(window):
    with pytest.raises(ValueError, match="pace window"):
        Pacer(window)
