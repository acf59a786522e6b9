"""The viewer's routes, as a FastAPI router over one episode folder (mounted by the REST app when
``orchestrator.record_dir`` is set, and by ``robocritic view``).

``GET {prefix}``: episode list; ``GET {prefix}/episodes/{ep}``: one episode's re-plan steps;
``GET {prefix}/episodes/{ep}/steps/{i}``: one re-plan in full. Bad indices are a 404 naming the valid
range; an unreadable file is a 422 with the reason; never a traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import HTMLResponse

from services.viewer.model import EpisodeSource, ViewerError
from services.viewer.pages import Links, episode_page, index_page, step_page


def render_index(src: EpisodeSource, links: Links) -> str:
    return index_page(src.rows(), links, str(src.path))


def render_episode(src: EpisodeSource, ep: int, links: Links) -> str:
    row = src.row(ep)
    return episode_page(row, [src.step(ep, i) for i in range(src.num_steps(ep))], links)


def render_step(src: EpisodeSource, ep: int, i: int, links: Links, fmt: str = "png") -> str:
    return step_page(src.step(ep, i), src.row(ep), links, fmt)


def viewer_router(
    episodes_dir: str | Path, *, prefix: str = "/viewer", dependencies: list[Any] | None = None
) -> APIRouter:
    """``episodes_dir``: an episode folder or a record_dir (its ``episodes/``); it may not exist yet."""
    src = EpisodeSource(episodes_dir)
    links = Links(prefix=prefix)
    router = APIRouter(prefix=prefix, tags=["viewer"], dependencies=[Depends(d) for d in dependencies or []])

    def answer(fn: Any, *args: Any) -> HTMLResponse:
        try:
            return HTMLResponse(fn(src, *args, links))
        except ViewerError as exc:
            raise HTTPException(exc.status, str(exc)) from None

    @router.get("", response_class=HTMLResponse, summary="Recorded episodes")
    def index() -> HTMLResponse:
        return answer(render_index)

    @router.get("/episodes/{ep}", response_class=HTMLResponse, summary="One episode's re-plan steps")
    def episode(ep: int) -> HTMLResponse:
        return answer(render_episode, ep)

    @router.get("/episodes/{ep}/steps/{i}", response_class=HTMLResponse, summary="One re-plan step in full")
    def step(ep: int, i: int) -> HTMLResponse:
        return answer(render_step, ep, i)

    router.source = src  # type: ignore[attr-defined]
    return router
