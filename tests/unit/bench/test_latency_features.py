"""bench/latency_features.py's pieces that run no episode: the arms' options and the capacity table it
reads from two load-test reports."""

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "bench"))

import latency_features  # noqa: E402


def test_all_is_every_feature_at_once_and_unknown_arms_are_refused():
    table = latency_features.arms(["base", "steered", "all"])
    assert table["base"] == (False, {}) and table["steered"] == (True, {})
    assert table["all"] == (
        True,
        {"speculate": True, "skip_spread": 2.41, "switch_delta": 0.1, "seam": "tiebreak"},
    )
    with pytest.raises(SystemExit, match="unknown"):
        latency_features.arms(["nope"])
    # A variant runs beside the features and does not change "all".
    assert latency_features.arms(["skip_p50"])["skip_p50"] == (True, {"skip_spread": 4.2})
    assert latency_features.arms(["skip@3.5"]) == {"skip@3.5": (True, {"skip_spread": 3.5})}
    with pytest.raises(SystemExit, match="skip@SPREAD"):
        latency_features.arms(["skip@wide"])
    # +carry, +kM and +bB add skip_carry, trigger_k and skip_budget to a skip arm
    assert latency_features.arms(["skip@3.2+carry", "skip@4.2+k2", "skip@4.2+b3"]) == {
        "skip@3.2+carry": (True, {"skip_spread": 3.2, "skip_carry": True}),
        "skip@4.2+k2": (True, {"skip_spread": 4.2, "trigger_k": 2}),
        "skip@4.2+b3": (True, {"skip_spread": 4.2, "skip_budget": 3}),
    }
    for bad in ("skip@3.2+fast", "skip@3.2+b", "skip@3.2+b-1", "skip@3.2+s0.1", "skip@model+s2"):
        with pytest.raises(SystemExit, match=r"\+carry, \+kM, \+bB"):
            latency_features.arms([bad])


def test_the_per_task_arm_reads_its_thresholds_from_a_selection_report(tmp_path):
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"thresholds": {"push-v3": 3.2, "hammer-v3": 0.0}}))
    got = latency_features.arms(["skip@tasks"], str(f))
    assert got == {"skip@tasks": (True, {"skip_spread_tasks": {"push-v3": 3.2, "hammer-v3": 0.0}})}
    with pytest.raises(SystemExit, match="--skip-tasks"):
        latency_features.arms(["skip@tasks"])
    f.write_text("{}")
    with pytest.raises(SystemExit, match="thresholds"):
        latency_features.arms(["skip@tasks"], str(f))
    with pytest.raises(SystemExit, match="not a skip_spread_tasks.py report"):
        latency_features.arms(["skip@tasks"], str(tmp_path / "missing.json"))


def _report(path, capacity, skipped, points=None):
    point = {"robots": 4, "passed": True, "p99_s": 20.0, "fallback_rate": 0.0, "throughput_steps_per_s": 0.2}
    path.write_text(
        json.dumps(
            {
                "capacity_robots": capacity,
                "command": f"robocritic loadtest --out {path.name}",
                "points": [
                    {**point, **extra, "selections": {"skipped": skipped} if skipped else {}, "steps": 40}
                    for extra in (points or [{}])
                ],
            }
        )
    )
    return str(path)


def test_the_learned_trigger_arm_asks_for_the_models_own_threshold(tmp_path):
    got = latency_features.arms(["skip@model"])  # the committed model
    assert 0 < got["skip@model"][1]["skip_score"] < 1 and got["skip@model"][0] is True
    assert latency_features.uses_model(got) and not latency_features.uses_model(
        latency_features.arms(["skip@3.2"])
    )
    # +sP: another threshold of the same model; with +bB, a budget too (the server still loads the model)
    assert latency_features.uses_model(latency_features.arms(["skip@model+s0.12+b3"]))
    assert latency_features.arms(["skip@model+s0.12+b3"])["skip@model+s0.12+b3"] == (
        True,
        {"skip_score": 0.12, "skip_budget": 3},
    )
    bad = tmp_path / "t.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="--skip-model"):
        latency_features.arms(["skip@model"], skip_model=str(bad))


def test_capacity_reads_both_reports(tmp_path):
    off, on = _report(tmp_path / "off.json", 4, 0), _report(tmp_path / "on.json", 5, 12)
    got = latency_features.capacities([f"paper-h100={off},{on}"])["paper-h100"]
    assert (got["off"], got["on"]) == (4, 5)
    assert got["on_points"]["4"]["skipped"] == 12 and got["off_points"]["4"]["skipped"] == 0
    assert "on.json" in got["on_from"]
    assert "reason" in latency_features.capacities([])
    with pytest.raises(SystemExit, match="PRESET=OFF.json,ON.json"):
        latency_features.capacities([f"paper-h100={off}"])


def test_throughput_is_compared_at_the_largest_robot_count_both_pass(tmp_path):
    off = _report(
        tmp_path / "off.json",
        4,
        0,
        [{"robots": 4, "throughput_steps_per_s": 0.18}, {"robots": 5, "passed": False}],
    )
    on = _report(
        tmp_path / "on.json",
        5,
        9,
        [{"robots": 4, "throughput_steps_per_s": 0.26}, {"robots": 5, "throughput_steps_per_s": 0.3}],
    )
    got = latency_features.capacities([f"paper-h100={off},{on}"])["paper-h100"]["throughput"]
    assert got == {"robots": 4, "off_steps_per_s": 0.18, "on_steps_per_s": 0.26, "gain": 0.444}
    none = _report(tmp_path / "none.json", 0, 0, [{"passed": False}])
    got = latency_features.capacities([f"paper-h100={none},{on}"])["paper-h100"]["throughput"]
    assert got["robots"] is None and "no robot count" in got["reason"]


def test_the_report_is_indented_json_with_one_line_per_episode():
    eps = [
        {"task": "push-v3", "ic": i, "success": i % 2 == 0, "fps_spread": [1.5, 2.0, 0.25]} for i in range(3)
    ]
    report = {
        "arms": {"steered": {"success": 0.5, "per_episode": eps}, "base": {"success": 0.1}},
        "command": "x",
    }
    text = latency_features.report_text(report)
    assert json.loads(text) == report
    lines = text.splitlines()
    assert sum('"fps_spread": [1.5, 2.0, 0.25]' in line for line in lines) == 3  # each record on its own line
    assert json.loads(latency_features.report_text({"command": "no arms"})) == {"command": "no arms"}
