import pytest
from pydantic import ValidationError

from services.common.settings import Settings, load_settings, parse_overrides, settings_error


def test_defaults_match_the_paper():
    s = Settings()
    assert (s.steering.num_samples, s.steering.num_candidates) == (100, 5)
    assert (s.steering.horizon, s.steering.execute_steps) == (32, 16)
    assert s.steering.gripper_weight == 0.5 and s.steering.deadline_s == 25.0


def test_priority_override_over_env_over_file(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("steering:\n  num_samples: 10\n  num_candidates: 3\npolicy:\n  backend: fromfile\n")
    env = {"ROBOCRITIC_STEERING__NUM_SAMPLES": "20", "ROBOCRITIC_ORCHESTRATOR__AUTH_TOKEN": "0123"}
    s = load_settings(cfg, ["steering.num_samples=30"], environ=env)
    assert s.steering.num_samples == 30
    assert s.steering.num_candidates == 3
    assert s.policy.backend == "fromfile"
    assert s.orchestrator.auth_token == "0123"  # stays a string, leading zero kept
    assert load_settings(cfg, environ=env).steering.num_samples == 20


def test_lists_and_bools_from_overrides():
    s = load_settings(overrides=["steering.gripper_dims=[2, 3]", "steering.debias=true"], environ={})
    assert s.steering.gripper_dims == (2, 3) and s.steering.debias is True


def test_per_task_trigger_thresholds_from_an_override():
    s = load_settings(overrides=['steering.skip_spread_tasks={"push-v3": 5.5, assembly-v3: 3.2}'], environ={})
    assert s.steering.skip_spread_tasks == {"push-v3": 5.5, "assembly-v3": 3.2}
    with pytest.raises(ValidationError, match="skip_spread_tasks"):
        load_settings(overrides=["steering.skip_spread_tasks={push-v3: -1}"], environ={})


@pytest.mark.parametrize(
    "bad, field",
    [
        (["steering.num_samples=abc"], "steering.num_samples"),
        (["steering.nonsense=1"], "steering.nonsense"),
        (["steering.execute_steps=64"], "steering"),
        (["orchestrator.grpc_port=70000"], "orchestrator.grpc_port"),
        (["steering.skip_score=0.1"], "steering.skip_model"),  # a learned trigger's threshold, no model
        (["steering.skip_score=2"], "steering.skip_score"),
    ],
)
def test_bad_values_name_the_field(bad, field):
    with pytest.raises(ValidationError) as e:
        load_settings(overrides=bad, environ={})
    assert field in str(e.value)


def test_malformed_override_and_missing_file(tmp_path):
    with pytest.raises(ValueError, match="section.key=value"):
        parse_overrides(["steering.num_samples"])
    with pytest.raises(FileNotFoundError):
        load_settings(tmp_path / "nope.yaml", environ={})
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ValueError, match="mapping"):
        load_settings(tmp_path / "list.yaml", environ={})


def test_malformed_yaml_is_a_value_error_naming_where_it_came_from(tmp_path):
    (tmp_path / "bad.yaml").write_text("steering:\n  num_samples: [1,\n")
    with pytest.raises(ValueError, match=r"settings file .*bad.yaml is not valid YAML .*line 3"):
        load_settings(tmp_path / "bad.yaml", environ={})
    with pytest.raises(ValueError, match="override steering.skip_spread_tasks is not valid YAML"):
        load_settings(overrides=["steering.skip_spread_tasks={a: ["], environ={})
    with pytest.raises(ValueError, match="environment variable ROBOCRITIC_STEERING__SKIP_SPREAD_TASKS"):
        load_settings(environ={"ROBOCRITIC_STEERING__SKIP_SPREAD_TASKS": "{x"})


def test_settings_error_is_one_line_per_field():
    with pytest.raises(ValidationError) as e:
        load_settings(overrides=["steering.num_candidates=-1", "orchestrator.grpc_port=70000"], environ={})
    line = settings_error(e.value)
    assert "\n" not in line and "pydantic.dev" not in line
    assert "steering.num_candidates: " in line and "orchestrator.grpc_port: " in line
