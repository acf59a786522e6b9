"""``robocritic view PATH``: browse a recorded episode folder (a ``record_dir`` or its ``episodes/``) in a
browser, served locally; or ``--export DIR`` to write the pages as static HTML files."""

from __future__ import annotations

import argparse
import socket
import sys
from pathlib import Path
from typing import Any

from services.viewer.model import resolve_episodes_dir


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="an episode folder (with index.jsonl) or a record_dir (with episodes/)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default loopback only)")
    p.add_argument("--port", type=int, default=8090, help="port to serve on (0: a free one)")
    p.add_argument("--export", metavar="DIR", default=None, help="write static HTML pages into DIR and exit")
    p.add_argument("--image-format", choices=("png", "jpeg"), default="png", help="frames in exported pages")


def build_app(path: str | Path) -> Any:
    from fastapi import FastAPI
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse, RedirectResponse

    from services.viewer.routes import viewer_router

    app = FastAPI(title="robocritic viewer", docs_url=None, redoc_url=None)
    app.include_router(viewer_router(path))

    @app.exception_handler(RequestValidationError)
    async def bad_request(_: Any, exc: RequestValidationError) -> JSONResponse:  # never echo the input back
        detail = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", ""))} for e in exc.errors()]
        return JSONResponse({"detail": detail}, status_code=422)

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/viewer")

    return app


def run(args: argparse.Namespace, settings: Any = None) -> int:
    episodes = resolve_episodes_dir(args.path)
    if not (episodes / "index.jsonl").is_file():
        print(
            f"robocritic view: no recorded episodes at {args.path} (expected index.jsonl there or in "
            f"{Path(args.path) / 'episodes'})",
            file=sys.stderr,
        )
        return 2
    if not 0 <= args.port <= 65535:
        print(f"robocritic view: --port must be in [0, 65535], got {args.port}", file=sys.stderr)
        return 2
    if args.export:
        from services.viewer.export import export_html

        index = export_html(episodes, args.export, image_format=args.image_format)
        print(f"robocritic view: wrote {index}")
        return 0
    import uvicorn

    sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        sock.close()
        print(f"robocritic view: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(build_app(episodes), log_level="warning", access_log=False))
    host = f"[{args.host}]" if ":" in args.host else args.host
    print(f"robocritic view: serving {episodes} on http://{host}:{port}/viewer (Ctrl-C stops)", flush=True)
    server.run(sockets=[sock])
    return 0
