"""``robocritic`` command line. Each command lives in the module of the service it belongs to and is
imported only when it runs, so ``robocritic --help`` stays fast and torch-free.

``--config FILE`` and ``--set SECTION.KEY=VALUE`` are read before the command (``robocritic --set a.b=1
serve``) or after it (``robocritic serve --set a.b=1``); ``--set`` after the command wins over one before.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

# (command path, module defining add_arguments(parser) and run(args, settings), help)
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("demo",), "services.demo", "the main job: base vs steered on the embedded default, with a report"),
    (("serve",), "services.serving", "the orchestrator gRPC API and REST critic over the configured models"),
    (
        ("loadtest",),
        "services.loadtest.cli",
        "load test: simulated robots against the step budget -> bench/results/loadtest.*",
    ),
    (
        ("view",),
        "services.viewer.cli",
        "browse recorded episodes (a record_dir) in a browser; --export DIR writes HTML",
    ),
    (
        ("collect",),
        "services.experiments.collect_cli",
        "collect labelled policy rollouts (and demonstrations)",
    ),
    (
        ("policy", "train"),
        "services.experiments.policy_train",
        "train the Diffusion Policy on demonstrations",
    ),
    (
        ("policy", "eval"),
        "services.experiments.policy_eval",
        "base success (and best-of-K oracle) of a policy",
    ),
    (
        ("critic", "pairs"),
        "services.critic.training.cli_pairs",
        "the paper's pair sets from labelled rollouts: counts table",
    ),
    (
        ("critic", "train"),
        "services.critic.training.cli_train",
        "train the compact CPU critic on rollout pairs",
    ),
    (
        ("critic", "eval"),
        "services.critic.training.evaluate",
        "offline critic accuracy: S-S, S-F, fine/coarse, OOD, unseen",
    ),
    (
        ("critic", "ensemble"),
        "services.critic.training.cli_ensemble",
        "one critic folder from trained compact critics (mean logit)",
    ),
    (
        ("critic", "sft"),
        "services.critic.models.vlm.sft_cli",
        "fine-tune the Qwen2.5-VL critic on the paper's pairs (HF Trainer / accelerate; multi-GPU, resume)",
    ),
    (
        ("worldmodel", "train"),
        "services.worldmodel.train_cli",
        "train a world model: --backend framepred (CPU frame predictor) or hunyuan (video model, GPU)",
    ),
    (
        ("worldmodel", "eval"),
        "services.worldmodel.eval_cli",
        "world model on held-out branch groups: MSE, action sensitivity, critic on predicted vs real frames",
    ),
    (
        ("worldmodel", "predict"),
        "services.worldmodel.predict_cli",
        "branch candidates again with predicted terminal frames (training data for a critic of predictions)",
    ),
    (
        ("eval", "steering"),
        "services.experiments.steering_eval",
        "in-loop success: base, oracle and critics on held-out ICs",
    ),
]


def _available() -> list[tuple[tuple[str, ...], str, str]]:
    out = []
    for path, module, help_ in COMMANDS:
        try:
            spec = importlib.util.find_spec(module)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            out.append((path, module, help_))
    return out


_VALUED_OPTIONS = ("--config", "--set")
_SUPPRESS = argparse.SUPPRESS


def _add_settings_options(p: argparse.ArgumentParser, *, after_command: bool = False) -> None:
    """The two options that make the settings. After a command their values go to their own names (absent
    unless given), since a subcommand's defaults would otherwise overwrite what was given before it."""
    prefix, default = ("command_", _SUPPRESS) if after_command else ("", None)
    p.add_argument(
        "--config",
        dest=f"{prefix}config",
        default=default,
        metavar="FILE",
        help="YAML settings file (see docs/configuration.md)",
    )
    p.add_argument(
        "--set",
        dest=f"{prefix}overrides",
        action="append",
        default=default if after_command else [],
        metavar="SECTION.KEY=VALUE",
        help="override one setting; repeatable (e.g. --set steering.num_samples=50)",
    )


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("robocritic")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown"


def _selected(argv: Sequence[str]) -> tuple[str, ...] | None:
    """The command path named in ``argv`` (options and their values skipped), if any."""
    words: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
        elif a in _VALUED_OPTIONS:
            skip = True
        elif not a.startswith("-"):
            words.append(a)
    paths = [p for p, _, _ in COMMANDS if tuple(words[: len(p)]) == p]
    return max(paths, key=len) if paths else None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robocritic", description="Test-time steering of robot policies with a learned pairwise critic."
    )
    parser.add_argument("--version", action="version", version=f"robocritic {_version()}")
    _add_settings_options(parser)
    subs = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    selected = _selected(argv)
    for path, module, help_ in _available():
        target = subs
        if len(path) == 2:
            if path[0] not in groups:
                grp = subs.add_parser(path[0], help=f"{path[0]} commands")
                groups[path[0]] = grp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
            target = groups[path[0]]
        p = target.add_parser(path[-1], help=help_, description=help_)
        p.set_defaults(_module=module)
        _add_settings_options(p, after_command=True)
        # Only the command being run imports its module (some pull in torch): --help stays fast.
        if path == selected:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    from services.common.settings import load_settings, settings_error

    config, command_config = args.config, getattr(args, "command_config", None)
    if config and command_config and config != command_config:
        print("robocritic: --config given before and after the command; give one", file=sys.stderr)
        return 2
    try:
        settings = load_settings(
            config or command_config, args.overrides + getattr(args, "command_overrides", [])
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"robocritic: bad settings: {settings_error(exc)}", file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).run(args, settings) or 0)
    except KeyboardInterrupt:
        print("robocritic: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
