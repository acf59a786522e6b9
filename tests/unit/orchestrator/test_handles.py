import pytest

ray = pytest.importorskip("ray")

from services.orchestrator.handles import frames_by_reference  # noqa: E402


def test_explicit_settings_win():
    assert frames_by_reference("reference", joined=False) is True
    assert frames_by_reference("value", joined=True) is False


def test_auto_goes_by_value_only_on_a_one_node_cluster_this_process_runs(monkeypatch):
    node = {"Alive": True}
    monkeypatch.setattr(ray, "nodes", lambda: [node, {"Alive": False}])
    assert frames_by_reference("auto", joined=False) is False
    assert frames_by_reference("auto", joined=True) is True  # a joined cluster may span nodes, or gain them
    monkeypatch.setattr(ray, "nodes", lambda: [node, dict(node)])
    assert frames_by_reference("auto", joined=False) is True
