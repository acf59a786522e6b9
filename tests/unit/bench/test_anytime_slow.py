"""bench/anytime_slow.py's pieces that run no episode: the per-arm summary and the refusal of a bad setup."""

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "bench"))

import anytime_slow  # noqa: E402

from services.experiments.runner import EpisodeResult  # noqa: E402


def _ep(success, replans, fallbacks=0, reasons=None, **counts):
    """An episode's result with ``counts`` (EpisodeResult's own names: partial, slow_steps, ...)."""
    return EpisodeResult(
        "push-v3", 100, 0, "critic", success, 10, None, replans, fallbacks,
        fallback_reasons=reasons or {}, wall_s=2.0 * replans, **counts,
    )  # fmt: skip


def test_the_summary_is_per_episode_for_success_and_per_re_plan_for_the_rest():
    late = {"world_model_deadline": 3}
    s = anytime_slow.summarise(
        [
            _ep(True, 4, partial=2, without_base=1, slow_steps=2),
            _ep(False, 6, fallbacks=3, slow_steps=4, fell_back_with_two_fast=1, reasons=late),
        ]
    )
    assert s["episodes"] == 2 and s["success"] == 0.5 and s["se"] == pytest.approx(0.3536, abs=1e-4)
    assert (
        s["replans"] == 10
        and s["fallback_rate"] == 0.3
        and s["fallback_reasons"] == {"world_model_deadline": 3}
    )
    assert s["partial_rate"] == 0.2 and s["partial_without_base_rate"] == 0.1 and s["slow_step_rate"] == 0.6
    assert s["fell_back_with_two_fast"] == 1 and s["wall_s_per_replan"] == 2.0


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--slow", "6"], "slow <= replicas"),
        (["--deadline", "0"], "--deadline > 0"),
        (["--ics", "0"], "--ics"),
    ],
)
def test_a_bad_setup_is_one_line_before_any_episode(argv, says, capsys, tmp_path):
    assert anytime_slow.main([*argv, "--out", str(tmp_path / "a.json")]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and not list(tmp_path.iterdir())
