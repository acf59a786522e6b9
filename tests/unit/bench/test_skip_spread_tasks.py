"""bench/skip_spread_tasks.py: per task the calls each threshold saved and the episodes it lost, and the
combination that saves most within the allowed loss."""

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "bench"))

import skip_spread_tasks  # noqa: E402


def _task(success, calls, n=10):
    return {"episodes": n, "success": success, "wm_calls_per_episode": calls}


def _report():
    return {
        "protocol": {"ics": [120, 130]},
        "options": {"steered": {}, "skip@3": {"skip_spread": 3.0}, "skip@5": {"skip_spread": 5.0}},
        "arms": {
            "steered": {"episodes": 20, "success": 0.9, "wm_calls_per_episode": 5.0,
                        "tasks": {"a": _task(0.9, 6.0), "b": _task(0.9, 4.0)}},
            # a: 3 saves 10 calls for free, 5 saves 30 and loses 2; b: 3 gains an episode (no credit),
            # 5 saves 20 and loses 1.
            "skip@3": {"tasks": {"a": _task(0.9, 5.0), "b": _task(1.0, 3.5)}},
            "skip@5": {"tasks": {"a": _task(0.7, 3.0), "b": _task(0.8, 2.0)}},
        },
    }  # fmt: skip


def test_each_tasks_options_count_calls_saved_and_losses_but_never_gains():
    table = skip_spread_tasks.options([_report()])
    assert table["a"] == [(0.0, 0.0, 0), (3.0, 10.0, 0), (5.0, 30.0, 2)]
    assert table["b"] == [(0.0, 0.0, 0), (3.0, 5.0, 0), (5.0, 20.0, 1)]


def test_losses_are_monotone_in_the_threshold_and_arms_may_come_from_several_reports():
    more = {
        "protocol": {"ics": [120, 130]},
        "options": {"skip@4": {"skip_spread": 4.0}, "skip@6": {"skip_spread": 6.0}},
        "arms": {
            "skip@4": {"tasks": {"a": _task(0.9, 4.0), "b": _task(0.9, 3.0)}},
            "skip@6": {"tasks": {"a": _task(1.0, 2.0), "b": _task(0.9, 1.0)}},  # a: lucky, charged 2
        },
    }
    table = skip_spread_tasks.options([more, _report()])
    assert [x for x, _, _ in table["a"]] == [0.0, 3.0, 4.0, 5.0, 6.0]
    assert table["a"][-1] == (6.0, 40.0, 2) and table["b"][-1] == (6.0, 30.0, 1)
    with pytest.raises(SystemExit, match="protocols"):
        skip_spread_tasks.options([{**more, "protocol": {"ics": [100, 110]}}, _report()])


@pytest.mark.parametrize(
    ("max_lost", "want"),
    [
        (0, {"a": 3.0, "b": 3.0}),
        (1, {"a": 3.0, "b": 5.0}),
        (2, {"a": 5.0, "b": 3.0}),
        (3, {"a": 5.0, "b": 5.0}),
    ],
)
def test_the_choice_saves_most_calls_within_the_allowed_loss(max_lost, want):
    picked = skip_spread_tasks.choose(skip_spread_tasks.options([_report()]), max_lost)
    assert {t: v[0] for t, v in picked.items()} == want
    assert sum(v[2] for v in picked.values()) <= max_lost


def test_main_writes_the_thresholds_and_the_settings_line(tmp_path):
    src, out = tmp_path / "r.json", tmp_path / "t.json"
    src.write_text(json.dumps(_report()))
    assert skip_spread_tasks.main([str(src), "--max-lost", "1", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["thresholds"] == {"a": 3.0, "b": 5.0}
    assert got["selected_on"]["expected_calls_change"] == pytest.approx(-30 / 100)
    assert json.loads(got["settings"].split("=", 1)[1].rstrip("'")) == got["thresholds"]


def test_a_report_without_the_arms_it_needs_is_refused():
    r = _report()
    del r["arms"]["steered"]
    with pytest.raises(SystemExit, match="steered"):
        skip_spread_tasks.options([r])
    r = _report()
    r["options"] = {"steered": {}}
    with pytest.raises(SystemExit, match="skip@X"):
        skip_spread_tasks.options([r])


def test_unreadable_or_old_reports_are_a_one_line_error(tmp_path, capsys):
    old = tmp_path / "old.json"
    r = _report()
    del r["arms"]["steered"]["tasks"]  # a report from before the per-task figures
    old.write_text(json.dumps(r))
    for bad in (str(old), str(tmp_path / "missing.json")):
        assert skip_spread_tasks.main([bad, "--out", str(tmp_path / "t.json")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("skip_spread_tasks:") and err.count("\n") == 1
