"""bench/trigger_features.py: what skipping the lowest re-plans of each trigger signal costs, against the
oracle (skip the cheapest) and blind skipping; bench/replan_value.py's pre-model features."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "bench"))

import replan_value  # noqa: E402
import trigger_features  # noqa: E402

from services.orchestrator.trigger import TriggerModel  # noqa: E402


def _replan(i, spread, outcomes, grip=0.0, opening=1.0):
    return {"replan": i, "spread": spread, "spread_exec": spread / 2, "grip_spread": grip,
            "state": [0.0, 0.0, 0.0, opening], "outcomes": outcomes}  # fmt: skip


def _report():
    # Ten re-plans in two episodes; the low-spread ones are the decisive ones (a grasp sits still).
    a = [_replan(i, 1.0 + i, [True, False, False, False, False] if i < 2 else [True] * 5) for i in range(5)]
    b = [_replan(i, 6.0 + i, [False] * 5) for i in range(5)]
    return {"episodes": [{"task": "t", "replans": a}, {"task": "u", "replans": b}]}


def test_a_skipped_replans_cost_is_the_best_outcome_less_the_average_draws():
    rs = trigger_features.rows([_report()])
    assert [r["cost"] for r in rs[:3]] == [0.8, 0.8, 0.0]
    assert all(r["cost"] == 0.0 for r in rs[5:])


def test_skipping_by_a_signal_that_skips_the_decisive_replans_costs_more_than_the_oracle():
    out = trigger_features.analyse(trigger_features.rows([_report()]), episodes=2)
    assert out["decisive_share"] == 0.2
    assert out["lost_if_all_skipped_per_100"] == 80.0
    # The two lowest spreads are the two decisive re-plans: skipping 20% by spread loses 1.6 episodes of 2.
    assert out["spread"]["0.2"]["lost_per_100_episodes"] == 80.0
    assert out["spread"]["0.2"]["decisive_skipped"] == 1.0 and out["spread"]["0.2"]["lost_se"] > 0
    assert out["oracle"]["0.5"] == {"lost_per_100_episodes": 0.0, "lost_se": 0.0, "decisive_skipped": 0.0}
    # Skipping late re-plans first is not what "early" does: it skips replan 0 of both episodes first.
    assert out["early"]["0.2"]["lost_per_100_episodes"] == 40.0
    assert "spread_rel" not in out  # not recorded in this report


def test_the_cli_writes_a_report_and_refuses_an_unreadable_one(tmp_path, capsys):
    src, out = tmp_path / "rv.json", tmp_path / "tf.json"
    src.write_text(json.dumps(_report()))
    assert trigger_features.main([str(src), "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["tasks"]) == {"t", "u"} and rep["all"]["replans"] == 10
    assert out.with_suffix(".png").stat().st_size > 0
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert trigger_features.main([str(bad), "--out", str(out)]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_the_features_measure_the_executed_part_and_the_gripper_alone():
    cands = np.zeros((3, 8, 4))
    cands[1, 4:, 0] = 1.0  # differs only after the executed part
    cands[2, :4, 3] = 0.5  # closes the gripper a little while executed
    f = replan_value.features(cands, np.array([1.0, 1.0, 1.0, 0.5]), execute=4)
    assert f["spread"] == round(np.sqrt(4.25), 4) and f["spread_exec"] == 0.5
    assert f["grip_spread"] == 0.5
    assert f["spread_rel"] == round(f["spread"] / f["motion"], 4) and f["motion"] > 0


def test_the_learned_signal_is_scored_by_a_model_fitted_on_the_other_reports_only():
    rng = np.random.default_rng(0)

    def report(shift):
        # Decisive re-plans are the early, low-spread ones: a signal no single feature ranks alone.
        reps = []
        for i in range(40):
            decisive = i % 2 == 0
            reps.append(_replan(i % 8 if decisive else 4 + i % 8, 3.0 + shift + rng.normal(),
                                [True, False, False, False, False] if decisive else [True] * 5))  # fmt: skip
        return {"episodes": [{"task": "t", "replans": reps}]}

    rs = trigger_features.rows([report(0.0), report(0.5)])
    trigger_features.cross_fit(rs)
    assert all("learned" in r for r in rs)
    decisive = np.array([r["cost"] > 0 for r in rs])
    learned = np.array([r["learned"] for r in rs])
    assert learned[decisive].mean() > learned[~decisive].mean()
    one = trigger_features.rows([report(0.0)])
    trigger_features.cross_fit(one)  # a single report has no other to fit on: no learned signal
    assert not any("learned" in r for r in one)


def test_logistic_recovers_a_separating_direction():
    x = np.linspace(-2, 2, 200)[:, None]
    w = trigger_features.logistic(np.hstack([x, np.zeros_like(x)]), (x[:, 0] > 0).astype(float))
    assert w[0] > 1.0 and abs(w[1]) < 1e-6


def test_the_learned_model_may_read_a_proprio_state_value_and_its_file_names_it(tmp_path, capsys):
    # Decisive exactly when the gripper is open (state[3] = 1): no candidate feature tells it apart.
    def report(n0):
        reps = [_replan(i, 3.0, [True, False, False, False, False] if i % 2 else [True] * 5,
                        opening=float(i % 2)) for i in range(n0, n0 + 20)]  # fmt: skip
        return {"episodes": [{"task": "t", "replans": reps}]}

    srcs = []
    for j, n0 in enumerate((0, 20)):
        srcs.append(tmp_path / f"rv{j}.json")
        srcs[-1].write_text(json.dumps(report(n0)))
    out, model = tmp_path / "tf.json", tmp_path / "trigger.json"
    args = [*map(str, srcs), "--out", str(out), "--fit-out", str(model), "--fit-share", "0.5"]
    assert trigger_features.main([*args, "--features", "spread,state[3]"]) == 0
    rep = json.loads(out.read_text())
    assert rep["learned_features"] == ["spread", "state[3]"]
    assert rep["all"]["learned"]["0.5"]["lost_per_100_episodes"] == 0.0  # skips the closed ones only
    m = TriggerModel.load(model)
    assert m.features == ("spread", "state[3]")
    assert (
        m.p_decisive({"spread": 3.0, "state[3]": 0.0})
        < m.skip_score
        < m.p_decisive({"spread": 3.0, "state[3]": 1.0})
    )
    for bad in ("spread,state[x]", "spread,spread", "gripper"):
        with pytest.raises(SystemExit):
            trigger_features.main([*args, "--features", bad])
    assert "--features" in capsys.readouterr().err
    assert trigger_features.main([*args, "--features", "state[9]"]) == 2  # the states have 4 values
    assert "cannot read" in capsys.readouterr().err
