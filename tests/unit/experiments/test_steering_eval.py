"""Selection diagnostics of ``robocritic eval steering`` (services/experiments/steering_eval.py)."""

import pytest

from services.experiments.runner import EpisodeResult
from services.experiments.steering_eval import diagnostics


def _ep(cands, chosen, ranks):
    return EpisodeResult(
        task="t",
        ic=100,
        seed=0,
        selector="critic",
        success=any(chosen),
        length=10,
        first_success=None,
        replans=len(cands),
        fallbacks=0,
        cand_successes=cands,
        chosen_success=chosen,
        chosen_rank=ranks,
    )


def test_diagnostics_count_only_the_informative_replans():
    # Re-plans: exactly one success (picked), exactly one (missed), two of five (picked), none, all five.
    eps = [_ep([1, 1], [True, False], [0, 3]), _ep([2, 0, 5], [True, False, True], [1, 2, 0])]
    d = diagnostics(eps, k=5)
    assert d["exactly_one_success_steps"] == 2 and d["picks_the_one_success"] == 0.5
    assert d["mixed_steps"] == 3 and d["picks_a_success_when_mixed"] == pytest.approx(2 / 3)
    assert d["top1_agreement_with_oracle"] == pytest.approx(2 / 5) and d["replans"] == 5
    assert d["chance"] == 0.2


def test_diagnostics_without_informative_replans_are_null():
    d = diagnostics([_ep([0, 5], [False, True], [0, 0])], k=5)
    assert d["picks_the_one_success"] is None and d["picks_a_success_when_mixed"] is None
    assert d["top1_agreement_with_oracle"] == 1.0


def test_mean_se_is_over_seeds_of_the_task_mean():
    from services.experiments.steering_eval import mean_se

    def ep(task, seed, ok):
        return EpisodeResult(
            task=task,
            ic=100,
            seed=seed,
            selector="critic",
            success=ok,
            length=1,
            first_success=None,
            replans=1,
            fallbacks=0,
        )

    # seed 0: both tasks solved (mean 1.0); seed 1: one of two (0.5) -> se = std([1, .5], ddof=1) / sqrt(2)
    eps = [ep("a", 0, True), ep("b", 0, True), ep("a", 1, True), ep("b", 1, False)]
    assert mean_se(eps, ["a", "b"]) == pytest.approx(0.25)


def _run_eval(argv, overrides):
    import argparse

    from services.common.settings import load_settings
    from services.experiments.steering_eval import add_arguments, run

    p = argparse.ArgumentParser()
    add_arguments(p)
    return run(p.parse_args(argv), load_settings(overrides=overrides, environ={}))


def test_an_arm_asking_for_the_learned_trigger_on_a_run_without_a_model_is_refused_naming_it(
    capsys, tmp_path
):
    argv = [
        "--arm",
        "gate=services/assets/critic@sim",
        "--arm-set",
        "gate.skip_score=0.1",
        "--out",
        str(tmp_path),
    ]
    assert _run_eval(argv, []) == 2
    err = capsys.readouterr().err
    assert "gate.skip_score" in err and "steering.skip_model" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())  # refused before any episode ran


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--worldmodel", "nope"], "unknown world model backend 'nope'"),
        (
            ["--arm", "a=services/assets/critic@framepred:/nonexistent"],
            "arm 'a': no world model at /nonexistent",
        ),
        (["--arm", "a=/nonexistent@sim"], "arm 'a': no critic at /nonexistent"),
    ],
)
def test_a_bad_arm_is_refused_naming_it_before_any_episode(argv, says, capsys, tmp_path):
    assert _run_eval([*argv, "--out", str(tmp_path)], []) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_a_worker_steers_with_the_trigger_model_its_arm_asks_for():
    from services.experiments import runner
    from services.experiments.runner import RunSpec

    model = "services/assets/trigger_draw_gripper.json"
    spec = RunSpec(policy_path="services/assets/policy", options={"skip_score": 0.1}, skip_model=model)
    try:
        runner._init(spec)
        opts = runner._W["options"]
        assert opts.skip_score == 0.1 and opts.trigger is not None
        assert opts.trigger.features == ("n_p50", "state[3]", "replan")
        runner._init(RunSpec(policy_path="services/assets/policy"))
        assert runner._W["options"].trigger is None
    finally:
        runner._W.clear()
