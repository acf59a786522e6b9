import pytest

from services.sim import tasks


def test_default_tasks_have_descriptions():
    assert isinstance(tasks.DEFAULT_TASKS, tuple) and len(tasks.DEFAULT_TASKS) == 5
    for t in tasks.DEFAULT_TASKS:
        assert t.endswith("-v3")
        assert tasks.describe(t) == tasks.TASK_DESCRIPTIONS[t]
    assert tasks.describe("basketball-v3") == "basketball"


def test_ic_numbering_and_splits():
    assert tasks.split_ic(0) == (0, 0)
    assert tasks.split_ic(53) == (1, 3)
    assert tasks.split_ic(149) == (2, 49)
    with pytest.raises(ValueError):
        tasks.split_ic(-1)
    ic = tasks.InitialCondition("push-v3", 120)
    assert (ic.block, ic.index) == (2, 20)
    splits = [set(tasks.DEMO_ICS), set(tasks.ROLLOUT_ICS), set(tasks.EVAL_ICS)]
    assert all(len(s) == 50 for s in splits)
    assert not (splits[0] & splits[1] or splits[0] & splits[2] or splits[1] & splits[2])


@pytest.mark.sim
def test_ic_selects_mt1_block_and_index():
    import metaworld

    expected = metaworld.MT1("push-v3", seed=1).train_tasks[3]
    got = tasks.metaworld_task("push-v3", 53)
    assert got.data == expected.data
    assert tasks.metaworld_task("push-v3", 3).data != got.data


def test_sim_task_takes_any_metaworld_v3_environment_and_refuses_others():
    import argparse

    assert tasks.sim_task("push-v3") == "push-v3" and tasks.sim_task("basketball-v3") == "basketball-v3"
    for bad in ("nope-v3", "push-v2", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="not a Meta-World v3 environment"):
            tasks.sim_task(bad)
