import numpy as np
import pytest

pytest.importorskip("metaworld")

from services.sim.env import SimEnv  # noqa: E402
from services.sim.experts import demo_seed, iter_demos, run_expert  # noqa: E402
from services.sim.tasks import DEFAULT_TASKS  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("task", DEFAULT_TASKS)
def test_noisy_expert_mostly_succeeds(task):
    eps = list(iter_demos(task, range(4), size=32, record_frames=False))
    # Over ic 0-49 the measured rates are 1.0, except door-open 0.92 (its expert fails on some ics
    # even without noise); 3 of 4 keeps the check robust on a small sample.
    assert sum(e.success for e in eps) >= 3
    for e in eps:
        if e.success:
            # stops POST_SUCCESS_STEPS after the first success
            assert e.length == e.first_success_step + 10
        assert np.all(np.abs(e.actions) <= 1.0)
        assert e.kind == "demo" and e.meta["noise_sd"] == pytest.approx(0.1)


def test_demo_is_deterministic_and_recorded():
    with SimEnv("button-press-topdown-v3", 5, size=32) as env:
        a = run_expert(env, seed=demo_seed(5))
        b = run_expert(env, seed=demo_seed(5))
        c = run_expert(env, seed=demo_seed(5, base_seed=1))
    assert np.array_equal(a.actions, b.actions) and not np.array_equal(a.actions, c.actions)
    assert a.seed == demo_seed(5) and a.ic == 5
    assert a.states.shape == (a.length + 1, 39) and a.states.dtype == np.float32
    assert np.array_equal(a.frame_steps, np.arange(0, a.length + 1, 5))
    assert a.frames.shape == (len(a.frame_steps), 32, 32, 3) and a.frames.dtype == np.uint8
