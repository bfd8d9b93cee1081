"""PNG figures of the evaluation report, drawn with Pillow (already a dependency; no plotting library):
grouped bar charts (:func:`bar_chart`), labelled image grids (:func:`image_grid`, the qualitative figure) and
per-task paired differences with their confidence intervals (:func:`difference_plot`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["CATEGORY_COLORS", "METHOD_COLORS", "METHOD_LABELS", "bar_chart", "difference_plot", "image_grid"]

METHOD_LABELS = {"drag3d": "Drag3D (a)", "structure-only": "+SA (b)", "semantic-only": "+SP (c)", "tow3d": "ToW3D"}
METHOD_COLORS = {"drag3d": (120, 132, 150), "structure-only": (110, 170, 120), "semantic-only": (200, 170, 80),
                 "tow3d": (225, 110, 40)}
_FALLBACK = [(90, 120, 200), (170, 90, 160), (80, 160, 170), (160, 80, 60)]
CATEGORY_COLORS = {"chair": (60, 110, 200), "car": (200, 60, 60), "table": (40, 150, 80)}


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def _text_size(draw, text: str, font) -> tuple[int, int]:
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
    return x1 - x0, y1 - y0


def _save(img, path) -> Path:
    from ..export import write_png

    return write_png(path, np.asarray(img.convert("RGB")))


def _fmt(v: float) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3f}"


def bar_chart(path, title: str, groups: list[str], series: list[str], values: dict, *, ylabel: str = "",
              note: str = "") -> Path:
    """Grouped bars: one group per entry of ``groups`` (e.g. categories and "average"), one bar per ``series``
    (method names; coloured by :data:`METHOD_COLORS`), heights ``values[(group, series)]`` (missing or None:
    no bar, "n/a"). Each bar carries its value. Writes a PNG and returns its path."""
    from PIL import Image, ImageDraw

    bar_w, gap, left, right, top, bottom, plot_h = 34, 30, 70, 20, 78, 56, 250
    n_s = max(1, len(series))
    group_w = n_s * bar_w + gap
    width = max(left + right + len(groups) * group_w, 420)
    height = top + plot_h + bottom
    img = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(img)
    f_title, f_small, f_tiny = _font(16), _font(12), _font(10)
    d.text((left, 8), title, fill=(20, 20, 20), font=f_title)
    if note:
        d.text((left, 30), note, fill=(90, 90, 90), font=f_tiny)
    # legend
    x = left
    for s in series:
        col = METHOD_COLORS.get(s, _FALLBACK[series.index(s) % len(_FALLBACK)])
        d.rectangle([x, 50, x + 12, 62], fill=col)
        label = METHOD_LABELS.get(s, s)
        d.text((x + 16, 49), label, fill=(40, 40, 40), font=f_small)
        x += 16 + _text_size(d, label, f_small)[0] + 14
    vals = [v for v in values.values() if v is not None and math.isfinite(v)]
    vmax = max([abs(v) for v in vals] + [1e-12])
    vmin = min(vals + [0.0])
    lo = min(0.0, vmin * 1.15)
    hi = vmax * 1.15 if vmax > 0 else 1.0
    y0 = top + plot_h

    def ypix(v):
        return y0 - (v - lo) / (hi - lo) * plot_h

    # axis and grid
    d.line([left - 4, top, left - 4, y0], fill=(60, 60, 60))
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        yy = ypix(v)
        d.line([left - 6, yy, width - right, yy], fill=(232, 232, 232) if k else (60, 60, 60))
        tw, th = _text_size(d, _fmt(v), f_tiny)
        d.text((left - 10 - tw, yy - th / 2 - 2), _fmt(v), fill=(80, 80, 80), font=f_tiny)
    if ylabel:
        d.text((4, top - 18), ylabel, fill=(60, 60, 60), font=f_small)
    for gi, g in enumerate(groups):
        gx = left + gi * group_w + gap / 2
        for si, s in enumerate(series):
            v = values.get((g, s))
            bx = gx + si * bar_w
            col = METHOD_COLORS.get(s, _FALLBACK[si % len(_FALLBACK)])
            if v is None or not math.isfinite(v):
                d.text((bx + 4, y0 - 14), "n/a", fill=(120, 120, 120), font=f_tiny)
                continue
            ya, yb = sorted((ypix(0.0), ypix(v)))
            d.rectangle([bx + 2, ya, bx + bar_w - 3, max(yb, ya + 1)], fill=col)
            label = _fmt(v)
            tw, th = _text_size(d, label, f_tiny)
            d.text((bx + bar_w / 2 - tw / 2, ya - th - 4), label, fill=(30, 30, 30), font=f_tiny)
        tw, _ = _text_size(d, g, f_small)
        d.text((gx + (n_s * bar_w) / 2 - tw / 2, y0 + 8), g, fill=(30, 30, 30), font=f_small)
    return _save(img, path)


def difference_plot(path, title: str, rows: list[tuple], *, note: str = "") -> Path:
    """Paired differences, one row per metric: ``rows`` of ``(label, {category: [d, ...]}, mean, lo, hi)`` with
    every value already oriented so that positive means "better" (``lo``/``hi`` None: no interval). Each row has
    its own horizontal scale, symmetric about the zero line (drawn at the same x in every row); a dot per task
    (coloured by :data:`CATEGORY_COLORS`), the mean as a black diamond and the interval as a black bar. Writes a
    PNG and returns its path."""
    from PIL import Image, ImageDraw

    label_w, plot_w, right, top, row_h, bottom = 190, 420, 70, 70, 44, 30
    width, height = label_w + plot_w + right, top + row_h * max(1, len(rows)) + bottom
    img = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(img)
    f_title, f_small, f_tiny = _font(16), _font(12), _font(10)
    d.text((8, 8), title, fill=(20, 20, 20), font=f_title)
    if note:
        d.text((8, 30), note, fill=(90, 90, 90), font=f_tiny)
    cats = [c for c in CATEGORY_COLORS if any(c in r[1] for r in rows)]
    cats += sorted({c for r in rows for c in r[1]} - set(cats))
    x = label_w
    for i, c in enumerate(cats):
        col = CATEGORY_COLORS.get(c, _FALLBACK[i % len(_FALLBACK)])
        d.ellipse([x, 50, x + 9, 59], fill=col)
        d.text((x + 13, 47), c, fill=(40, 40, 40), font=f_small)
        x += 13 + _text_size(d, c, f_small)[0] + 14
    x0 = label_w + plot_w / 2
    d.line([x0, top - 6, x0, top + row_h * len(rows)], fill=(60, 60, 60))
    d.text((label_w, top + row_h * len(rows) + 8), "<- Drag3D better", fill=(90, 90, 90), font=f_tiny)
    tw, _ = _text_size(d, "ToW3D better ->", f_tiny)
    d.text((label_w + plot_w - tw, top + row_h * len(rows) + 8), "ToW3D better ->", fill=(90, 90, 90), font=f_tiny)
    for ri, (label, by_cat, mean, lo, hi) in enumerate(rows):
        yc = top + ri * row_h + row_h / 2
        d.line([label_w, yc + row_h / 2, label_w + plot_w, yc + row_h / 2], fill=(235, 235, 235))
        d.text((8, yc - 7), label, fill=(30, 30, 30), font=f_small)
        vals = [v for vs in by_cat.values() for v in vs if v is not None and math.isfinite(v)]
        vals += [v for v in (mean, lo, hi) if v is not None and math.isfinite(v)]
        span = max([abs(v) for v in vals] + [1e-12]) * 1.1
        xpix = lambda v, span=span: x0 + v / span * (plot_w / 2 - 6)  # noqa: E731
        for ci, c in enumerate(cats):
            col = CATEGORY_COLORS.get(c, _FALLBACK[ci % len(_FALLBACK)])
            for k, v in enumerate(by_cat.get(c, [])):
                if v is None or not math.isfinite(v):
                    continue
                yy = yc - 10 + 4 * ci + (k % 2)  # categories on their own line, so the dots do not hide each other
                d.ellipse([xpix(v) - 3, yy - 3, xpix(v) + 3, yy + 3], fill=col)
        if lo is not None and hi is not None:
            d.line([xpix(lo), yc + 8, xpix(hi), yc + 8], fill=(0, 0, 0), width=2)
            for v in (lo, hi):
                d.line([xpix(v), yc + 4, xpix(v), yc + 12], fill=(0, 0, 0), width=2)
        if mean is not None and math.isfinite(mean):
            xm = xpix(mean)
            d.polygon([(xm, yc + 3), (xm + 5, yc + 8), (xm, yc + 13), (xm - 5, yc + 8)], fill=(0, 0, 0))
            d.text((label_w + plot_w + 6, yc - 6), _fmt(mean), fill=(30, 30, 30), font=f_tiny)
        tw, _ = _text_size(d, _fmt(span), f_tiny)
        d.text((label_w + plot_w - tw, yc - row_h / 2 + 2), f"±{_fmt(span)}", fill=(150, 150, 150), font=f_tiny)
    return _save(img, path)


def image_grid(path, rows: list[tuple[str, list]], columns: list[str], *, title: str = "",
               tile: int | None = None) -> Path:
    """A grid of image tiles with column headers and row labels. ``rows``: ``(label, [tile or None, ...])``
    with tiles as (H, W, 3) arrays/tensors (uint8 or float in [0, 1]) or PNG paths; None leaves a blank cell.
    Writes a PNG and returns its path."""
    from PIL import Image, ImageDraw

    def load(t):
        if t is None:
            return None
        if isinstance(t, (str, Path)):
            return Image.open(t).convert("RGB")
        a = np.asarray(t.detach().cpu() if hasattr(t, "detach") else t)
        if a.dtype != np.uint8:
            a = np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)
        return Image.fromarray(a)

    loaded = [(label, [load(t) for t in tiles]) for label, tiles in rows]
    sizes = [im.size for _, ims in loaded for im in ims if im is not None]
    size = tile or (sizes[0][0] if sizes else 128)
    label_w, head_h, title_h, pad = 150, 26, 30 if title else 0, 4
    width = label_w + len(columns) * (size + pad) + pad
    height = title_h + head_h + len(loaded) * (size + pad) + pad
    img = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(img)
    f_head, f_label = _font(15), _font(12)
    if title:
        d.text((pad, 6), title, fill=(20, 20, 20), font=_font(16))
    for ci, c in enumerate(columns):
        tw, _ = _text_size(d, c, f_head)
        d.text((label_w + pad + ci * (size + pad) + size / 2 - tw / 2, title_h + 4), c, fill=(20, 20, 20),
               font=f_head)
    for ri, (label, ims) in enumerate(loaded):
        y = title_h + head_h + ri * (size + pad)
        for li, line in enumerate(_wrap(label, 20)[:6]):
            d.text((pad, y + 6 + 15 * li), line, fill=(40, 40, 40), font=f_label)
        for ci, im in enumerate(ims):
            if im is None:
                continue
            if im.size != (size, size):
                im = im.resize((size, size))
            img.paste(im, (label_w + pad + ci * (size + pad), y))
    return _save(img, path)


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    if cur:
        lines.append(cur)
    return lines
