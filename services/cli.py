"""``robocritic`` command line. Each command lives in the module of the service it belongs to and is
imported only when it runs, so ``robocritic --help`` stays fast and torch-free."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

# (command path, module defining add_arguments(parser) and run(args, settings), help)
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("demo",), "services.demo", "the main job: base vs steered on the embedded default, with a report"),
    (("collect",), "services.sim.collect_cli", "collect labelled policy rollouts (and demonstrations)"),
    (("policy", "train"), "services.policy.cli_train", "train the Diffusion Policy on demonstrations"),
    (("policy", "eval"), "services.policy.cli_eval", "base success (and best-of-K oracle) of a policy"),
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robocritic", description="Test-time steering of robot policies "
                                     "with a learned pairwise critic.")
    parser.add_argument("--config", help="YAML settings file (see docs/configuration.md)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one setting; repeatable (e.g. --set steering.num_samples=50)")
    subs = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for path, module, help_ in _available():
        target = subs
        if len(path) == 2:
            if path[0] not in groups:
                grp = subs.add_parser(path[0], help=f"{path[0]} commands")
                groups[path[0]] = grp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
            target = groups[path[0]]
        p = target.add_parser(path[-1], help=help_, description=help_)
        p.set_defaults(_module=module)
        # Argument definitions are cheap functions in each command module (no heavy imports at top level).
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    from services.common.settings import load_settings

    try:
        settings = load_settings(args.config, args.overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"robocritic: bad settings: {exc}", file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).run(args, settings) or 0)
    except KeyboardInterrupt:
        print("robocritic: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
