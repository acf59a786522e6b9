import numpy as np

from services.episodes.episode import Episode
from services.experiments.runner import Job, _summarise


def _episode(actions, replan, **extras):
    t = len(actions)
    return Episode(
        task="push-v3",
        ic=0,
        seed=1,
        kind="rollout",
        states=np.zeros((t + 1, 3), np.float32),
        actions=np.asarray(actions, np.float32),
        rewards=np.zeros(t, np.float32),
        successes=np.zeros(t, np.bool_),
        frames=np.zeros((0, 2, 2, 3), np.uint8),
        frame_steps=np.zeros(0, np.int32),
        frame_stride=4,
        extras={"replan_steps": np.asarray(replan, np.int32), **extras},
    )


def test_an_episode_summary_has_its_seam_jerk_and_the_steering_options_counts():
    a = np.zeros((8, 4))
    a[4:, 0] = 0.5  # one boundary, at 4, with a jump of 0.5
    ep = _episode(
        a,
        [0, 4],
        skipped=np.array([True, False]),
        partial=np.array([False, True]),
        kept_base=np.array([False, False]),
        fps_spread=np.array([0.01, 2.0], np.float32),
        switch_margin=np.array([0.0, 0.25], np.float32),
    )
    r = _summarise(Job("push-v3", 0, 1), "critic", ep)
    assert r.seam_jerk == 0.5 and r.replans == 2
    assert (r.skipped, r.partial, r.kept_base) == (1, 1, 0)
    assert r.fps_spread == [np.float32(0.01), 2.0] and r.switch_margin == [0.0, 0.25]
    # one chunk, no boundary: no seam jerk (null in JSON)
    assert _summarise(Job("push-v3", 0, 1), "base", _episode(a, [0])).seam_jerk is None


def test_an_episode_summary_counts_speculation_hits_and_misses():
    ep = _episode(
        np.zeros((12, 4)),
        [0, 4, 8],
        speculation=np.array(["none", "hit", "miss"]),
    )
    r = _summarise(Job("push-v3", 0, 1), "remote", ep)
    assert (r.spec_hits, r.spec_misses, r.speculation) == (1, 1, ["none", "hit", "miss"])


def test_every_steering_option_a_session_can_ask_for_reaches_a_remote_robots_session():
    # A remote arm whose option the runner dropped would silently run as plain steering.
    from dataclasses import fields

    from services.experiments.runner import _REMOTE_OPTIONS
    from services.orchestrator.session_options import SESSION_OPTIONS
    from services.orchestrator.step import StepOptions

    askable = set(SESSION_OPTIONS) & {f.name for f in fields(StepOptions)}
    # steering and seed: the remote selector's own arguments; execute_steps: the robot executes the
    # spec's own; debias: the server's setting in these runs.
    assert askable - {"steering", "seed", "execute_steps", "debias"} <= set(_REMOTE_OPTIONS)
    assert "skip_score" in _REMOTE_OPTIONS
    assert "speculate" in _REMOTE_OPTIONS  # a session option the steerer does not see (the pipeline does)


def test_a_workers_error_reaches_the_pool_picklable_naming_the_episode(monkeypatch):
    import pickle
    import threading

    import pytest

    from services.experiments import runner

    class HoldsALock(Exception):  # as a gRPC error does: the pool could not send it back
        def __init__(self) -> None:
            super().__init__("INVALID_ARGUMENT: options.skip_score")
            self.lock = threading.RLock()

    def fail(job):
        raise HoldsALock()

    monkeypatch.setattr(runner, "_run", fail)
    with pytest.raises(RuntimeError) as e:
        runner._indexed_run((0, Job("push-v3", 7, 2)))
    text = str(pickle.loads(pickle.dumps(e.value)))
    assert text == "push-v3 ic 7 seed 2: HoldsALock: INVALID_ARGUMENT: options.skip_score"
