"""The validation curve of a run as a PNG (AP, AP25, AP25mm and RoI recall against the step).

Drawn with Pillow alone (a dependency already), so training needs no plotting library. The
Trainer redraws DIR/validation.png after every validation; `plot_history(history, path)` draws
any run's history (the list kept in its checkpoints).
"""
from __future__ import annotations

import io
from pathlib import Path

from sdt6d_warp._io import atomic_write_bytes

SERIES = (("AP", (31, 119, 180)), ("AP25", (255, 127, 14)), ("AP25mm", (44, 160, 44)), ("roi_recall", (150, 150, 150)))


def plot_history(history: list[dict], path: str | Path, title: str = "validation", size=(720, 420)) -> bool:
    """Write the curve; returns False (and writes nothing) when no entry has validation figures."""
    from PIL import Image, ImageDraw

    rows = [h for h in history if "AP" in h]
    if not rows:
        return False
    W, H = size
    left, right, top, bottom = 60, 130, 36, 44
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    steps = [int(h["step"]) for h in rows]
    s0, s1 = 0, max(max(steps), 1)
    sx = lambda s: left + (W - left - right) * (s - s0) / max(s1 - s0, 1)  # noqa: E731
    sy = lambda v: H - bottom - (H - top - bottom) * min(max(v, 0.0), 1.0)  # noqa: E731
    d.rectangle([left, top, W - right, H - bottom], outline=(0, 0, 0))
    for k in range(11):
        y = sy(k / 10)
        d.line([left, y, W - right, y], fill=(230, 230, 230))
        d.text((left - 30, y - 6), f"{k / 10:.1f}", fill=(0, 0, 0))
    for k in range(6):
        s = s0 + (s1 - s0) * k / 5
        d.text((sx(s) - 12, H - bottom + 6), f"{int(s)}", fill=(0, 0, 0))
    d.text((left + (W - left - right) // 2 - 12, H - 18), "step", fill=(0, 0, 0))
    d.text((left, 10), title, fill=(0, 0, 0))
    for n, (name, colour) in enumerate(SERIES):
        pts = [(sx(int(h["step"])), sy(float(h[name]))) for h in rows if name in h and h[name] == h[name]]
        if len(pts) > 1:
            d.line(pts, fill=colour, width=2)
        for x, y in pts:
            d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        ly = top + 16 * n
        d.line([W - right + 10, ly + 6, W - right + 30, ly + 6], fill=colour, width=3)
        last = f" {rows[-1][name]:.3f}" if name in rows[-1] else ""
        d.text((W - right + 34, ly), f"{name}{last}", fill=(0, 0, 0))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue(), make_parents=True)
    return True
