"""``python -m services.loadtest.server [--config FILE] [--set k=v ...] [robocritic serve options]``:
``robocritic serve`` with the latency-model backends registered (``policy/worldmodel/critic.backend:
latency``, each section's ``path`` = the cost model's JSON file), in embedded mode unless ``--mode`` says
otherwise (``robocritic loadtest --stack-mode ray``). Prints the same ready line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from services import serve_cli
    from services.common.settings import load_settings
    from services.loadtest.latency import register

    p = argparse.ArgumentParser(prog="python -m services.loadtest.server", description=__doc__)
    p.add_argument("--config", help="YAML settings file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    serve_cli.add_arguments(p)
    # Embedded unless asked: one process, no Ray start-up; `--mode ray` puts the latency backends in Serve
    # replicas (the deployments await async backends on their event loops).
    p.set_defaults(mode="embedded")
    args = p.parse_args(argv)
    try:
        settings = load_settings(args.config, args.overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"loadtest server: bad settings: {exc}", file=sys.stderr)
        return 2
    register()
    return serve_cli.run(args, settings)


if __name__ == "__main__":
    sys.exit(main())
