"""The in-process steered robot: what reaches the steering core, and where the diagnostics come from."""

import dataclasses

import numpy as np
import pytest

from services.common.types import Observation
from services.experiments.selectors import SteeredSelector
from services.orchestrator.steerer import StepOptions


class _Policy:
    def sample(self, obs, n, seed=None):
        return np.random.default_rng(seed).uniform(-1, 1, (n, 4, 4)).astype(np.float32)


class _Outcomes:
    def __init__(self, k):
        self.success = np.arange(k) == 1
        self.progress = np.linspace(0, 1, k).astype(np.float32)
        self.frames = np.zeros((k, 4, 8, 3), np.uint8)


class _LearnedWM:
    def __init__(self):
        self.seen = []

    def predict(self, obs, candidates):
        self.seen.append(obs)
        return np.zeros((len(candidates), 4, 8, 3), np.uint8)


class _Truth:
    def __init__(self):
        self.seen = []

    def predict_outcomes(self, obs, candidates):
        self.seen.append((obs, candidates))
        return _Outcomes(len(candidates))


class _Critic:
    def compare(self, task, a, b):
        return np.full(len(a), 0.5)


def _obs():
    return Observation(
        task="push-v3",
        state=np.zeros((2, 39), np.float32),
        images={"corner": np.zeros((4, 8, 3), np.uint8)},
        extras={"sim_state": np.arange(5, dtype=np.float64)},
    )


def test_a_pixels_only_robot_never_shows_the_snapshot_to_the_steering_core():
    wm, truth = _LearnedWM(), _Truth()
    sel = SteeredSelector(
        _Policy(), wm, _Critic(), StepOptions(num_samples=8, num_candidates=3), truth=truth, robot="pixels"
    )
    try:
        chunk, record = sel(_obs())
    finally:
        sel.close()
    assert wm.seen and all(not o.extras for o in wm.seen)
    assert "corner" in wm.seen[0].images and wm.seen[0].state.shape == (2, 39)
    # The diagnostics simulate the very candidates the step weighed, from the harness's own snapshot.
    ((obs, cands),) = truth.seen
    assert "sim_state" in obs.extras and cands.shape == (3, 4, 4)
    assert record["cand_success"].tolist() == [False, True, False] and record["step_ms"] > 0
    assert chunk.shape == (4, 4)


def test_a_full_robot_passes_the_snapshot_and_unknown_robots_are_refused():
    wm = _LearnedWM()
    sel = SteeredSelector(_Policy(), wm, _Critic(), StepOptions(num_samples=8, num_candidates=3))
    try:
        sel(_obs())
    finally:
        sel.close()
    assert "sim_state" in wm.seen[0].extras
    with pytest.raises(ValueError, match="robot"):
        SteeredSelector(_Policy(), wm, _Critic(), StepOptions(), robot="lidar")


def test_a_seam_aware_robot_measures_each_step_against_its_last_chunks_unexecuted_tail():
    sel = SteeredSelector(
        _Policy(),
        _LearnedWM(),
        _Critic(),
        StepOptions(num_samples=8, num_candidates=3, execute_steps=2, seam="tiebreak"),
    )
    calls = []
    step = sel.steerer.step

    async def spy(obs, options=None, **kw):
        calls.append(kw.get("previous"))
        return await step(obs, options, **kw)

    sel.steerer.step = spy
    try:
        first, record = sel(_obs())
        sel(_obs())
    finally:
        sel.close()
    assert calls[0] is None
    np.testing.assert_array_equal(calls[1], first[2:])  # what the robot did not execute of the first chunk
    assert {"skipped", "partial", "fps_spread", "switch_margin", "kept_base"} <= set(record)
    assert not record["skipped"] and record["fps_spread"] > 0


def test_an_in_process_episode_spends_its_skip_budget_as_a_session_does():
    wm = _LearnedWM()
    opts = StepOptions(num_samples=8, num_candidates=3, skip_spread=1e9, skip_budget=2)
    sel = SteeredSelector(_Policy(), wm, _Critic(), opts)
    try:
        chosen = []
        for seq in range(4):
            sel(dataclasses.replace(_obs(), seq=seq))
            chosen.append(len(wm.seen))
    finally:
        sel.close()
    assert chosen == [0, 0, 1, 2]  # two skipped steps, then every step runs the world model
