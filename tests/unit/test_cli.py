import subprocess
import sys

from services.cli import COMMANDS, main


def test_help_lists_every_available_command():
    out = subprocess.run([sys.executable, "-m", "services.cli", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert all(w in out for w in ("demo", "collect", "policy", "critic"))
    # --help must stay light: no torch import for listing commands.
    code = "import sys, services.cli as c; c.build_parser(); print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
    assert all(len(path) in (1, 2) for path, _, _ in COMMANDS)


def test_bad_override_is_a_clear_cli_error(capsys):
    assert main(["--set", "steering.num_samples=abc", "demo"]) == 2
    err = capsys.readouterr().err
    assert "steering.num_samples" in err and "Traceback" not in err
