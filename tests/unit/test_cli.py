import importlib
import subprocess
import sys

import pytest

from services.cli import COMMANDS, main


def test_help_lists_every_available_command():
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert all(w in out for w in ("demo", "collect", "policy", "critic"))
    # --help must stay light: no torch import for listing commands.
    code = "import sys, services.cli as c; c.build_parser(); print('torch' in sys.modules)"
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
    )
    assert all(len(path) in (1, 2) for path, _, _ in COMMANDS)


@pytest.mark.parametrize(
    "argv, names",
    [
        (["--set", "steering.num_samples=abc"], "steering.num_samples"),
        (["--set", "steering.num_candidates=-1", "--set", "steering.nonsense=1"], "steering.nonsense"),
        (["--set", "steering.skip_spread_tasks={push-v3: ["], "override steering.skip_spread_tasks"),
        (["--config", "BAD_YAML"], "is not valid YAML"),
    ],
)
def test_bad_settings_are_one_line_naming_the_field(argv, names, capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("steering: [1,\n")
    assert main([str(bad) if a == "BAD_YAML" else a for a in argv] + ["demo"]) == 2
    err = capsys.readouterr().err
    assert names in err and "Traceback" not in err and "pydantic.dev" not in err
    assert len(err.strip().splitlines()) == 1, err


def test_settings_options_are_read_after_the_command_too(monkeypatch, tmp_path):
    module = importlib.import_module(dict((p[0], m) for p, m, _ in COMMANDS if len(p) == 1)["serve"])
    seen = []
    monkeypatch.setattr(module, "run", lambda args, settings: seen.append(settings) or 0)
    argv = [
        "--set",
        "steering.num_samples=7",
        "--set",
        "steering.debias=true",
        "serve",
        "--set",
        "steering.num_candidates=3",
        "--set",
        "steering.num_samples=9",
    ]
    assert main(argv) == 0
    s = seen[-1].steering
    assert (s.num_samples, s.num_candidates, s.debias) == (9, 3, True)  # after the command wins
    cfg = tmp_path / "c.yaml"
    cfg.write_text("steering:\n  num_samples: 11\n")
    assert main(["serve", "--config", str(cfg)]) == 0 and seen[-1].steering.num_samples == 11
    assert main(["--config", str(cfg), "serve", "--config", str(tmp_path / "other.yaml")]) == 2
    assert main(["serve", "--set", "steering.num_samples=abc"]) == 2


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("robocritic ")


@pytest.mark.parametrize("command", [["eval", "steering"], ["demo"], ["policy", "eval"], ["collect"]])
def test_an_unknown_task_is_refused_on_the_command_line_before_any_episode(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([*command, "--tasks", "push-v3", "nope-v3"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown task 'nope-v3'" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, says",
    [
        (["policy", "eval", "--ics", "5", "3"], "--ics must be a non-empty range"),
        (["policy", "eval", "--out", "UNMAKEABLE"], "--out: cannot make"),
        (["collect", "--out", "UNMAKEABLE", "--ics", "0", "1"], "--out: cannot make"),
        (["eval", "steering", "--out", "UNMAKEABLE"], "--out: cannot make"),
        (["critic", "pairs", "--episodes", "MISSING"], "no episode folder at"),
    ],
)
def test_a_bad_folder_or_range_is_one_line_before_any_episode(argv, says, capsys, tmp_path):
    (tmp_path / "file").write_text("x")
    paths = {"UNMAKEABLE": str(tmp_path / "file" / "out"), "MISSING": str(tmp_path / "nope")}
    assert main([paths.get(a, a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
