"""``python -m services.loadtest.server [--config FILE] [--set k=v ...] [robocritic serve options]``:
``robocritic serve`` with the latency-model backends registered (``policy/worldmodel/critic.backend:
latency``, each section's ``path`` = the cost model's JSON file), in embedded mode unless ``--mode`` says
otherwise. Prints the same ready line."""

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
    # The latency backends are async and share one GPU-slot pool: embedded mode (the Serve deployments
    # call their backends synchronously on one model thread), whatever `robocritic serve` defaults to.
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
