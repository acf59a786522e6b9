"""Pictures for the viewer's pages, inline (no files, no network): frames as ``data:`` URIs, action chunks
as small SVG line plots."""

from __future__ import annotations

import base64
import html
import io

import numpy as np
from PIL import Image

IMAGE_FORMATS = {
    "png": ("PNG", "image/png", {"compress_level": 6}),
    "jpeg": ("JPEG", "image/jpeg", {"quality": 90}),
}
_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")


def data_uri(frame: np.ndarray, fmt: str = "png") -> str:
    """A ``uint8 [h, w, 3]`` frame as a ``data:image/...;base64,`` URI (PNG is lossless)."""
    name, mime, kw = IMAGE_FORMATS[fmt]
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(buf, format=name, **kw)
    return f"data:{mime};base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


def img_tag(frame: np.ndarray | None, alt: str, fmt: str = "png", css: str = "frame", size: int = 160) -> str:
    if frame is None:
        box = f"width:{size}px;height:{size}px"
        return f'<div class="{css} missing" style="{box}">{html.escape(alt)}: not recorded</div>'
    h, w = frame.shape[:2]
    # ``size`` is the height: a composite frame of n camera views shows n square tiles, not a squashed one.
    width = max(1, round(size * w / h))
    return (
        f'<img class="{css}" src="{data_uri(frame, fmt)}" alt="{html.escape(alt)}" '
        f'title="{html.escape(alt)}" width="{width}" height="{size}">'
    )


def chunk_svg(chunk: np.ndarray, execute_steps: int, width: int = 200, height: int = 70) -> str:
    """Each action dimension over the chunk's horizon, in [-1, 1]; the shaded part is what gets executed."""
    a = np.asarray(chunk, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 2 or not np.isfinite(a).all():
        return '<span class="muted">no chunk</span>'
    h, d = a.shape
    lo, hi = min(-1.0, float(a.min())), max(1.0, float(a.max()))
    xs = np.linspace(2, width - 2, h)

    def y(v: np.ndarray) -> np.ndarray:
        return 2 + (hi - v) / (hi - lo) * (height - 4)

    ex = xs[min(max(execute_steps, 1), h) - 1]
    parts = [
        f'<svg class="chunk" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        f'role="img" aria-label="action chunk, {h} steps x {d} dims">',
        f'<rect x="0" y="0" width="{ex:.1f}" height="{height}" fill="#eef4ff"/>',
        f'<line x1="0" x2="{width}" y1="{y(np.array(0.0)):.1f}" y2="{y(np.array(0.0)):.1f}" stroke="#bbb"/>',
    ]
    for j in range(d):
        pts = " ".join(f"{px:.1f},{py:.1f}" for px, py in zip(xs, y(a[:, j]), strict=True))
        parts.append(
            f'<polyline fill="none" stroke="{_COLORS[j % len(_COLORS)]}" stroke-width="1.3" points="{pts}"/>'
        )
    parts.append("</svg>")
    return "".join(parts)


def legend(d: int) -> str:
    names = ["x", "y", "z", "gripper"] if d == 4 else [f"a{j}" for j in range(d)]
    return " ".join(
        f'<span style="color:{_COLORS[j % len(_COLORS)]}">&#9644; {html.escape(n)}</span>'
        for j, n in enumerate(names)
    )


def prob_color(p: float) -> str:
    """Red (0) - white (0.5) - green (1) for a win probability."""
    t = max(0.0, min(1.0, float(p)))
    if t >= 0.5:
        s = (t - 0.5) * 2
        r, g, b = int(255 - 155 * s), int(255 - 55 * s), int(255 - 155 * s)
    else:
        s = (0.5 - t) * 2
        r, g, b = 255, int(255 - 155 * s), int(255 - 155 * s)
    return f"#{r:02x}{g:02x}{b:02x}"
