"""Server-rendered HTML pages of the viewer (no scripts, no external resources).

Every page is built from a :class:`Links` object, so the same renderers serve the live routes
(``/viewer/...``) and a static export (relative file names). Elements carrying counts have ``data-*``
attributes (``data-episodes``, ``data-steps``, ``data-fallbacks``, ``data-k``, ...) for tests and scripts.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from typing import Any

from services.viewer.images import chunk_svg, img_tag, legend, prob_color
from services.viewer.model import EpisodeRow, StepView

CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:16px 24px;color:#222}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}tr.fb td{background:#fff4e0}
.chosen{outline:3px solid #2a7;background:#eaffea}.base{outline:3px dashed #d80}
.cands{display:flex;flex-wrap:wrap;gap:10px}.card{border:1px solid #ccc;padding:6px;border-radius:4px}
.frame{image-rendering:pixelated;border:1px solid #999;display:block}.missing{background:#eee;color:#888;
font-size:12px;display:flex;align-items:center;justify-content:center;text-align:center}
.muted{color:#888}.why{background:#f7f7ff;border-left:4px solid #57c;padding:6px 10px;margin:8px 0}
.fallback{background:#fff4e0;border-left:4px solid #d80;padding:6px 10px}.bar{background:#7ab;height:10px}
nav a{margin-right:12px}td.win{font-weight:bold}caption{caption-side:top;text-align:left;width:60ch;
padding:4px 0}
"""


@dataclass(frozen=True)
class Links:
    """URL scheme: ``live`` (routes under ``prefix``) or static files (``live=False``, relative links)."""

    prefix: str = "/viewer"
    live: bool = True

    def index(self, depth: int = 0) -> str:
        return f"{self.prefix}" if self.live else "../" * depth + "index.html"

    def episode(self, ep: int, depth: int = 0) -> str:
        return f"{self.prefix}/episodes/{ep}" if self.live else "../" * depth + f"episode_{ep:06d}/index.html"

    def step(self, ep: int, i: int, depth: int = 1) -> str:
        """``depth`` 1: linked from a page inside the episode's folder; 0: from the index."""
        if self.live:
            return f"{self.prefix}/episodes/{ep}/steps/{i}"
        return ("" if depth == 1 else f"episode_{ep:06d}/") + f"step_{i:04d}.html"


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def page(title: str, body: str) -> str:
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f"<style>{CSS}</style></head><body>{body}</body></html>"
    )


def _opt(v: Any) -> str:
    return '<span class="muted">-</span>' if v is None else _e(v)


def index_page(rows: list[EpisodeRow], links: Links, folder: str) -> str:
    head = (
        "<tr><th>#</th><th class=l>task</th><th class=l>kind</th><th class=l>outcome</th><th>re-plan "
        "steps</th>"
        "<th>control steps</th><th>fallbacks</th><th>dropped obs</th><th class=l>steering</th>"
        "<th>seed</th><th class=l>session</th></tr>"
    )
    body = []
    for r in rows:
        body.append(
            f'<tr class="{"fb" if r.fallbacks else ""}" data-episode="{r.index}" data-steps="{r.steps or 0}" '
            f'data-fallbacks="{r.fallbacks or 0}" data-outcome="{_e(r.outcome)}">'
            f'<td><a href="{links.episode(r.index)}">{r.index}</a></td><td class=l>{_e(r.task)}</td>'
            f"<td class=l>{_e(r.kind)}</td><td class=l>{_e(r.outcome)}</td><td>{_opt(r.steps)}</td>"
            f"<td>{r.length}</td>"
            f"<td>{_opt(r.fallbacks)}</td><td>{_opt(r.dropped)}</td>"
            f"<td class=l>{_opt(None if r.steering is None else ('on' if r.steering else 'off'))}</td>"
            f"<td>{r.seed}</td><td class=l><code>{_e(r.session_id)}</code></td></tr>"
        )
    table = (
        f"<table><thead>{head}</thead><tbody>{''.join(body)}</tbody></table>"
        if rows
        else '<p class="muted">No episodes recorded yet: an episode is written when its session ends.</p>'
    )
    steps = sum(r.steps or 0 for r in rows)
    fbs = sum(r.fallbacks or 0 for r in rows)
    return page(
        "robocritic episodes",
        (
            f'<h1>Recorded episodes</h1><p id="summary" data-episodes="{len(rows)}" data-steps="{steps}" '
            f'data-fallbacks="{fbs}">{len(rows)} episodes, {steps} re-plan steps, {fbs} fallbacks in '
            f"<code>{_e(folder)}</code>.</p>{table}"
        ),
    )


def _step_status(v: StepView) -> str:
    if not v.steering:
        return "base (steering off)"
    if v.speculation == "hit":
        d = f", state {v.speculation_distance:.3g} from the prediction" if v.speculation_distance else ""
        return f"speculative (planned ahead{d}): " + _plain_status(v)
    return _plain_status(v)


def _plain_status(v: StepView) -> str:
    if v.fallback:
        return f"fallback: {v.reason}"
    if v.selection == "skipped":
        pick = "candidate 0" if v.chosen == 0 else f"carried candidate {v.chosen} on"
        return f"skipped: {pick} (the candidates agreed)"
    if v.kept_base:
        return "kept candidate 0 (conservative switch)"
    if v.selection == "partial":
        return f"chose {v.chosen} of the {len(v.voted)} that arrived (partial)"
    if v.selection == "reduced":
        return f"chose {v.chosen} of {len(v.voted)} (reduced: the candidates nearly agreed)"
    return f"chose {v.chosen}"


def episode_page(row: EpisodeRow, views: list[StepView], links: Links) -> str:
    hdr = (
        "<tr><th>step</th><th>seq</th><th>control step</th><th class=l>observation</th><th "
        "class=l>result</th>"
        "<th>K</th><th class=l>votes</th><th>total ms</th><th>dropped</th></tr>"
    )
    trs = []
    for v in views:
        votes = " ".join(f"{c.index}:{c.votes:g}" for c in v.candidates if c.votes is not None)
        trs.append(
            f'<tr class="{"fb" if v.fallback else ""}" data-step="{v.i}" data-chosen="{v.chosen}" '
            f'data-fallback="{int(v.fallback)}" data-selection="{_e(v.selection)}" '
            f'data-speculation="{_e(v.speculation)}">'
            f'<td><a href="{links.step(v.episode, v.i, 1)}">{v.i}</a></td>'
            f"<td>{v.seq}</td><td>{v.replan_step}</td><td "
            f"class=l>{img_tag(v.obs_frame, 'observation', size=64)}</td>"
            f"<td class=l>{_e(_step_status(v))}</td><td>{len(v.candidates)}</td><td class=l>{_e(votes)}</td>"
            f"<td>{v.timings.get('total', 0.0):.1f}</td><td>{v.dropped}</td></tr>"
        )
    steps = (
        f"<table><thead>{hdr}</thead><tbody>{''.join(trs)}</tbody></table>"
        if views
        else f'<p class="muted">Episode kind {_e(row.kind)!s} has no steering records.</p>'
    )
    return page(
        f"episode {row.index}",
        (
            f'<nav><a href="{links.index(1)}">&larr; all episodes</a></nav>'
            f"<h1>Episode {row.index}: {_e(row.task)}</h1>"
            f'<p id="summary" data-episode="{row.index}" data-steps="{len(views)}" '
            f'data-fallbacks="{row.fallbacks or 0}">'
            f"outcome <b>{_e(row.outcome)}</b>, {len(views)} re-plan steps, {row.length} control steps, "
            f"{_opt(row.fallbacks)} fallbacks, {_opt(row.dropped)} dropped observations; kind "
            f"{_e(row.kind)}, "
            f"seed {row.seed}, session <code>{_e(row.session_id)}</code>, file "
            f"<code>{_e(row.file)}</code>.</p>{steps}"
        ),
    )


def vote_matrix(v: StepView) -> str:
    k = len(v.candidates)
    if v.pairwise is None:
        why = (
            "steering was off (no candidates to compare)"
            if not v.steering
            else "the critic did not finish this step"
        )
        return f'<p class="muted" id="matrix" data-k="0">No vote matrix: {why}.</p>'
    head = "".join(f"<th>vs {j}</th>" for j in range(k))
    rows = []
    for c in v.candidates:
        cells = []
        for j in range(k):
            p = float(v.pairwise[c.index, j])
            if j == c.index:
                cells.append('<td class="muted">-</td>')
            else:
                cls = ' class="win"' if p > 0.5 else ""
                cells.append(f'<td{cls} style="background:{prob_color(p)}" data-p="{p:.4f}">{p:.3f}</td>')
        mark = "chosen" if c.chosen else ""
        rows.append(
            f'<tr class="{mark}" data-candidate="{c.index}"><th>{c.index}{" &#9733;" if c.chosen else ""}'
            f"</th>{''.join(cells)}<td><b>{_opt(c.votes if c.votes is None else f'{c.votes:g}')}</b></td>"
            f"<td>{_opt(None if c.margin is None else f'{c.margin:+.3f}')}</td></tr>"
        )
    return (
        f'<table id="matrix" data-k="{k}"><caption>Cell (row i, column j): the critic\'s probability that '
        f"candidate i's predicted outcome shows more task progress than candidate j's. A cell above 0.5 is "
        f"a vote for the row.</caption><thead><tr><th>cand.</th>{head}<th>votes</th><th>margin</th></tr>"
        f"</thead><tbody>{''.join(rows)}</tbody></table>"
    )


def _timings(v: StepView) -> str:
    total = max(v.timings.get("total", 0.0), 1e-9)
    rows = "".join(
        f'<tr data-stage="{_e(n)}"><td class=l>{_e(n)}</td><td>{ms:.1f}</td><td class=l style="width:220px">'
        f'<div class="bar" style="width:{min(100.0, 100 * ms / total):.0f}%"></div></td></tr>'
        for n, ms in v.timings.items()
    )
    head = "<thead><tr><th class=l>stage</th><th>ms</th><th></th></tr></thead>"
    return f'<table id="timings">{head}{rows}</table>'


def step_page(v: StepView, row: EpisodeRow, links: Links, fmt: str = "png") -> str:
    nav = [
        f'<a href="{links.index(1)}">all episodes</a>',
        f'<a href="{links.episode(v.episode, 1)}">episode {v.episode}</a>',
    ]
    if v.i > 0:
        nav.append(f'<a href="{links.step(v.episode, v.i - 1)}">&larr; step {v.i - 1}</a>')
    if v.i + 1 < v.steps:
        nav.append(f'<a href="{links.step(v.episode, v.i + 1)}">step {v.i + 1} &rarr;</a>')
    status = (
        f'<div class="fallback" id="fallback" data-reason="{_e(v.reason)}"><b>Fallback</b> '
        f"({_e(v.reason)}): the base sample was executed.</div>"
        if v.fallback
        else ""
    )
    why = "".join(f"<p>{_e(s)}</p>" for s in v.explanation)
    cards = []
    for c in v.candidates:
        base = v.fallback and c.index == 0
        cls = "card chosen" if c.chosen else ("card base" if base else "card")
        tag = " &#9733; chosen" if c.chosen else (" &mdash; executed (base sample)" if base else "")
        cards.append(
            f'<div class="{cls}" data-candidate="{c.index}" data-chosen="{int(c.chosen)}">'
            f"<div><b>candidate {c.index}</b>{tag}</div><div class=muted>sample #{c.sample_index} of "
            f"{_opt(v.num_samples)}; votes {_opt(c.votes if c.votes is None else f'{c.votes:g}')}</div>"
            f"{img_tag(c.frame, f'predicted terminal frame of candidate {c.index}', fmt)}"
            f"{chunk_svg(c.chunk, v.execute_steps)}</div>"
        )
    dims = v.executed.shape[1] if v.executed.ndim == 2 else 0
    return page(
        f"episode {v.episode} step {v.i}",
        (
            f"<nav>{' '.join(nav)}</nav><h1>Episode {v.episode} ({_e(row.task)}), re-plan step {v.i} of "
            f"{v.steps}</h1>"
            f'<p id="summary" data-episode="{v.episode}" data-step="{v.i}" data-chosen="{v.chosen}" '
            f'data-fallback="{int(v.fallback)}" data-k="{len(v.candidates)}">seq {v.seq}, control step '
            f"{v.replan_step}, executes {v.execute_steps} steps; {v.dropped} stale observations dropped "
            "before it. "
            f"Result: <b>{_e(_step_status(v))}</b>.</p>{status}<div class=why id=why><b>Why:</b>{why}</div>"
            '<div class="cands"><div class="card"><div><b>observation</b></div><div class=muted>what '
            "the robot sent"
            f"</div>{img_tag(v.obs_frame, 'observation', fmt)}<div class=muted>executed chunk"
            f"{' (the base sample: fallback)' if v.fallback else ''}:</div>"
            f"{chunk_svg(v.executed, v.execute_steps)}</div></div>"
            f"<h2>Candidates and their predicted terminal frames</h2><p>{legend(dims)} "
            f'<span class="muted">(shaded: the executed first {v.execute_steps} steps)</span></p>'
            f'<div class="cands">{"".join(cards) or "<p class=muted>No candidates (steering off).</p>"}</div>'
            f"<h2>Pairwise votes</h2>{vote_matrix(v)}<h2>Stage timings</h2>{_timings(v)}"
        ),
    )
