"""A static copy of the viewer (plain HTML files, images inline): what a report folder links to, and what
``robocritic view PATH --export DIR`` writes. Layout: ``index.html``, ``episode_NNNNNN/index.html`` and
``episode_NNNNNN/step_NNNN.html``."""

from __future__ import annotations

import html
import os
from pathlib import Path

from services.viewer.model import EpisodeSource, resolve_episodes_dir
from services.viewer.pages import Links, episode_page, index_page, page, step_page


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def export_html(
    episodes_dir: str | Path,
    out_dir: str | Path,
    *,
    image_format: str = "png",
    max_episodes: int | None = None,
) -> Path:
    """Write the viewer's pages for every episode (the first ``max_episodes``) into ``out_dir``; returns
    the path of ``index.html``. ``image_format`` "jpeg" makes pages ~3x lighter (lossy frames)."""
    src = EpisodeSource(episodes_dir)
    out = Path(out_dir)
    links = Links(live=False)
    rows = src.rows()[: max_episodes if max_episodes is not None else None]
    _write(out / "index.html", index_page(rows, links, str(src.path)))
    for row in rows:
        views = [src.step(row.index, i) for i in range(src.num_steps(row.index))]
        folder = out / f"episode_{row.index:06d}"
        _write(folder / "index.html", episode_page(row, views, links))
        for v in views:
            _write(folder / f"step_{v.i:04d}.html", step_page(v, row, links, image_format))
    return out / "index.html"


def link_report(
    report_dir: str | Path,
    record_dir: str | Path,
    *,
    image_format: str = "jpeg",
    max_episodes: int | None = None,
) -> Path:
    """For ``robocritic demo``: export the recorded episodes of ``record_dir`` into ``<report_dir>/viewer/``
    and write ``<report_dir>/viewer.html`` pointing at it (and at ``robocritic view`` for the live viewer).
    Returns the path of ``viewer.html``; nothing recorded gives a page that says so. A step page is
    ~40 KB (K=3, 128 px) with JPEG frames; ``max_episodes`` caps the export (the live viewer always shows them all)."""
    report = Path(report_dir)
    episodes = resolve_episodes_dir(record_dir)
    index = export_html(episodes, report / "viewer", image_format=image_format, max_episodes=max_episodes)
    n = len(EpisodeSource(episodes).rows())
    cmd = f"robocritic view {html.escape(str(Path(record_dir).resolve()))}"
    _write(
        report / "viewer.html",
        page(
            "robocritic episode viewer",
            (
                f'<h1>Episode viewer</h1><p id="summary" data-episodes="{n}"><a '
                f'href="{index.relative_to(report)}">'
                f"{n} recorded episodes</a> (static copy, frames as {html.escape(image_format)}).</p>"
                f"<p>Live viewer over the same recordings: <code>{cmd}</code></p>"
            ),
        ),
    )
    return report / "viewer.html"
