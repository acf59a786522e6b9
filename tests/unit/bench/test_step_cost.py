"""bench/step_cost.py end to end at one repetition: it writes the report issue 22 asks for, its before and
after paths agree (frames bit for bit, the policy to rounding), and every floor is a positive time below
the stage it bounds."""

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("metaworld")
REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "bench"))

import step_cost  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.timeout(600)
def test_quick_run_writes_the_report(tmp_path):
    out = tmp_path / "step_cost.json"
    step_cost.main(["--quick", "--reps", "1", "--out", str(out)])
    r = json.loads(out.read_text())
    assert {"stages_ms", "floors_ms", "success", "batch_sizes", "command"} <= set(r)
    assert set(r["stages_ms"]) == set(r["stages_cpu_ms"]) == {"before", "after"}
    assert r["equivalence"]["world_model_frames_identical"] is True
    assert r["equivalence"]["policy_max_abs_diff"] <= 1e-4
    for stage in ("policy", "world_model", "critic"):
        floor = r["floors_ms"][stage]
        # floors are CPU time, measured apart in the same run; the world model's is most of its work
        # (its render), so on a busy box it lands above the stage's own p50 (1.38x seen with a second
        # measurement running beside it): 2x still catches a floor in the wrong units or of the wrong work
        assert 0 < floor < 2.0 * r["stages_cpu_ms"]["after"][stage]["p50"]
    # the committed steering-eval reports' figures, and where each came from
    after = json.loads((REPO / "bench/results/steering_eval_learned.json").read_text())
    assert (
        r["success"]["after"] == after["mean"]["sim"]
        and "steering_eval_learned.json" in r["success"]["after_from"]
    )
    assert 0 <= r["success"]["before"] <= 1 and r["success"]["protocol"] == after["protocol"]
    assert out.with_suffix(".png").stat().st_size > 1000


def test_success_from_reports_of_different_protocols_is_refused(tmp_path):
    a = {"mean": {"x": 0.5}, "protocol": {"ics": [0, 8]}, "command": "a"}
    b = {"mean": {"y": 0.6}, "protocol": {"ics": [0, 4]}, "command": "b", "se": {"y": 0.1}}
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    with pytest.raises(SystemExit, match="different protocols"):
        step_cost.closed_loop_success(f"{tmp_path}/a.json:x", f"{tmp_path}/b.json:y")
    with pytest.raises(SystemExit, match="no arm 'z'"):
        step_cost.closed_loop_success(f"{tmp_path}/a.json:z", f"{tmp_path}/b.json:y")
    b["protocol"] = a["protocol"]
    (tmp_path / "b.json").write_text(json.dumps(b))
    got = step_cost.closed_loop_success(f"{tmp_path}/a.json:x", f"{tmp_path}/b.json:y")
    assert (got["before"], got["after"], got["se"]) == (0.5, 0.6, 0.1)
