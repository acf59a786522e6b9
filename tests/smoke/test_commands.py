"""CI smoke configuration of every data/training command, end to end on real Meta-World and a real (tiny,
briefly trained) Diffusion Policy: demos -> policy train -> collect -> policy eval."""

import json

import pytest

from services.cli import main
from services.sim.dataset import EpisodeStore

pytestmark = pytest.mark.sim
TASK = "push-v3"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("smoke")


@pytest.fixture(scope="module")
def policy_dir(workdir):
    demos = workdir / "demos"
    assert main(["collect", "--demos", "--out", str(demos), "--tasks", TASK, "--ics", "0", "2"]) == 0
    assert len(EpisodeStore(demos)) == 2
    out = workdir / "policy"
    assert main(["policy", "train", "--demos", str(demos), "--out", str(out), "--max-steps", "5",
                 "--batch-size", "16", "--down-dims", "16,32"]) == 0
    stats = json.loads((out / "demo_stats.json").read_text())
    assert stats[TASK]["demos"] == 2
    return out


def test_collect_records_labelled_rollouts(workdir, policy_dir, capsys):
    out = workdir / "rollouts"
    rc = main(["--set", f"policy.path={policy_dir}", "collect", "--out", str(out), "--tasks", TASK,
               "--ics", "50", "51", "--seeds", "2", "--workers", "0"])
    assert rc == 0
    store = EpisodeStore(out)
    assert len(store) == 2 and {m.seed for m in store} == {0, 1}
    ep = store.load(0)
    assert ep.frames.shape[1:] == (128, 128, 3) and ep.frames.std() > 0
    assert ep.frame_stride == 5 and ep.length <= json.loads((policy_dir / "demo_stats.json").read_text())[TASK][
        "mean_demo_length"] * 1.5 + 1
    counts = json.loads(capsys.readouterr().out)["episodes"][TASK]
    assert counts["success"] + counts["failure"] == 2


def test_policy_eval_writes_the_baseline_report(workdir, policy_dir):
    out = workdir / "report"
    rc = main(["--set", f"policy.path={policy_dir}", "--set", "steering.num_samples=8", "policy", "eval",
               "--tasks", TASK, "--ics", "100", "101", "--seeds", "1", "--workers", "0", "--out", str(out)])
    assert rc == 0

    def no_nan(const):
        raise AssertionError(f"report holds {const}, which is not JSON")

    res = json.loads((out / "policy_baseline.json").read_text(), parse_constant=no_nan)
    row = res["tasks"][TASK]
    assert row["base_se"] is None  # one seed: no spread to report
    assert row["episodes"] == 1 and 0.0 <= row["base_success"] <= 1.0 and 0.0 <= row["oracle_success"] <= 1.0
    assert set(res["mean"]) >= {"base_success", "oracle_success"} and res["command"].startswith("robocritic")
    assert (out / "policy_baseline.png").stat().st_size > 1000


def test_commands_fail_clearly_without_a_policy(tmp_path, capsys):
    assert main(["--set", f"policy.path={tmp_path}", "policy", "eval", "--quick"]) == 2
    assert "no policy checkpoint" in capsys.readouterr().err
