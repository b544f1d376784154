"""The demo's picture: estimated and ground-truth poses drawn over the reference camera's view.

Two panels of one reference view side by side, the estimates on the left and the ground truth
on the right, under a title with the figures and above a legend. The background is the
reference depth image cut to its measured pixels and shaded as a relief (grey; light from the
upper left on normals estimated from depth differences; black where nothing was measured).
Each pose is drawn as its model's surface points projected into the camera: a translucent fill
where the points lie in front of the measured surface (within `visible_tolerance` metres, so
what the pile hides stays hidden) and the outline of the whole projected silhouette, labelled.

Colours: an estimate is green when correct and red when wrong; a GT is green when a correct
estimate found it, red when none did, grey when less than BOP's 10 % of it is visible (BOP does
not count those). Correctness is `match_estimates`, BOP's matching at one threshold: in
descending score, each estimate is compared with the GT of its object that no correct estimate
has found yet; it is correct, and finds that GT, when the smallest MSSD (metrics.pose_error, with
the object's symmetries) is below `threshold` x the object's diameter.

Lengths in metres; poses model->world with T_w2c the reference camera's world->camera.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

GREEN = (60, 215, 95)
RED = (240, 65, 55)
GREY = (150, 150, 150)
PANEL_WIDTH = 640
DEFAULT_THRESHOLD = 0.2  # MSSD / diameter: the middle of BOP's 0.05 .. 0.5 thresholds


@dataclass
class PoseMatch:
    """Per estimate: correct, and its smallest MSSD / diameter to a GT not yet found (inf: none of
    its object); per GT: found by a correct estimate, and the estimate that found it (-1: none)."""

    correct: np.ndarray  # (E,) bool
    error: np.ndarray  # (E,) float
    found: np.ndarray  # (G,) bool
    found_by: np.ndarray  # (G,) int


def match_estimates(est_obj_ids, est_scores, est_poses, gt_obj_ids, gt_poses, models: Mapping,
                    threshold: float = DEFAULT_THRESHOLD) -> PoseMatch:
    """Greedy matching of estimates to GT by MSSD (see the module docstring).

    est_poses (E, 4, 4), gt_poses (G, 4, 4): model->world (any one frame for both; MSSD does not
    depend on it). models: {obj_id: metrics.bop_ap.EvalModel} in metres."""
    import torch

    from .metrics.pose_error import mssd_batch

    est_obj_ids = np.asarray(est_obj_ids, np.int64).reshape(-1)
    gt_obj_ids = np.asarray(gt_obj_ids, np.int64).reshape(-1)
    est_poses = np.asarray(est_poses, np.float64).reshape(-1, 4, 4)
    gt_poses = np.asarray(gt_poses, np.float64).reshape(-1, 4, 4)
    E, G = len(est_obj_ids), len(gt_obj_ids)
    rel = np.full((E, G), np.inf)  # MSSD / diameter of every same-object pair
    for obj in set(est_obj_ids.tolist()) & set(gt_obj_ids.tolist()):
        e, g = np.flatnonzero(est_obj_ids == obj), np.flatnonzero(gt_obj_ids == obj)
        ee, gg = np.repeat(e, len(g)), np.tile(g, len(e))
        m = models[int(obj)]
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        err = mssd_batch(t(est_poses[ee, :3, :3]), t(est_poses[ee, :3, 3]), t(gt_poses[gg, :3, :3]),
                         t(gt_poses[gg, :3, 3]), t(m.pts), m.syms).numpy()
        rel[ee, gg] = err / m.diameter
    correct, error = np.zeros(E, bool), np.full(E, np.inf)
    found, found_by = np.zeros(G, bool), np.full(G, -1, np.int64)
    for i in np.argsort(-np.asarray(est_scores, np.float64).reshape(-1), kind="stable"):
        free = np.where(found, np.inf, rel[i])
        j = int(np.argmin(free)) if G else -1
        if j < 0 or not np.isfinite(free[j]):
            continue
        error[i] = free[j]
        if free[j] < threshold:
            correct[i], found[j], found_by[j] = True, True, i
    return PoseMatch(correct, error, found, found_by)


# ---------------------------------------------------------------------------------------------
# drawing
# ---------------------------------------------------------------------------------------------
def shade_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1]: a grey relief of a depth image (0 where there is no depth)."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape)
    z = np.where(valid, depth, np.median(depth[valid]))
    # a 3x3 mean over the valid neighbours, so sensor noise does not speckle flat surfaces
    zp, vp = np.pad(z * valid, 1), np.pad(valid.astype(np.float64), 1)
    H, W = z.shape
    box = lambda a: sum(a[dy:dy + H, dx:dx + W] for dy in range(3) for dx in range(3))  # noqa: E731
    z = np.where(valid, box(zp) / np.maximum(box(vp), 1), z)
    gu = np.gradient(z, axis=1) / z * 60.0  # relative slope; a 1 % step per pixel is steep
    gv = np.gradient(z, axis=0) / z * 60.0
    n = np.stack([-gu, -gv, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = np.array([-0.45, -0.55, 0.7])
    light /= np.linalg.norm(light)
    d = depth[valid]
    lo, hi = np.percentile(d, 1), np.percentile(d, 99)
    near = 1.0 - np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)  # near = a little brighter
    grey = np.clip(0.18 + 0.55 * np.clip(n @ light, 0, 1) + 0.22 * near, 0, 1)
    return np.where(valid, grey, 0.0)


def crop_to_depth(depth: np.ndarray, K: np.ndarray, margin: float = 0.04):
    """(depth, K) cut to the box of the measured pixels plus `margin` of the image size a side,
    keeping the image's aspect ratio (the box grows along the short side)."""
    K = np.asarray(K, np.float64)
    H, W = depth.shape
    ys, xs = np.nonzero(depth > 0)
    if not len(ys):
        return depth, K
    x0, x1 = xs.min() - margin * W, xs.max() + 1 + margin * W
    y0, y1 = ys.min() - margin * H, ys.max() + 1 + margin * H
    w, h = x1 - x0, y1 - y0
    if w / h < W / H:
        w = h * W / H
    else:
        h = w * H / W
    w, h = min(int(np.ceil(w)), W), min(int(np.ceil(h)), H)
    cx, cy = 0.5 * (xs.min() + xs.max() + 1), 0.5 * (ys.min() + ys.max() + 1)
    x0 = int(np.clip(round(cx - w / 2), 0, W - w))
    y0 = int(np.clip(round(cy - h / 2), 0, H - h))
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return depth[y0:y0 + h, x0:x0 + w], K


def _shift_or(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a disc of `radius` pixels."""
    if radius <= 0:
        return mask
    out = mask.copy()
    H, W = mask.shape
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dx * dx + dy * dy > radius * radius or (dx == 0 and dy == 0):
                continue
            out[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] |= \
                mask[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    return out


def _erode(mask: np.ndarray, radius: int) -> np.ndarray:
    return ~_shift_or(~mask, radius)


@dataclass
class Drawn:
    """A pose to draw: the model's points (P, 3) in its frame, its model->world pose, a colour
    and a label."""

    points: np.ndarray
    pose: np.ndarray
    colour: tuple
    label: str = ""


def _silhouettes(item: Drawn, depth: np.ndarray, K: np.ndarray, T_w2c: np.ndarray, tolerance: float, splat: int):
    """(y0, x0, whole silhouette, visible part) of one pose in an image of depth's size, or None."""
    H, W = depth.shape
    T = T_w2c @ np.asarray(item.pose, np.float64)
    pc = np.asarray(item.points, np.float64) @ T[:3, :3].T + T[:3, 3]
    pc = pc[pc[:, 2] > 1e-3]
    if not len(pc):
        return None
    u = np.round(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    if not inside.any():
        return None
    u, v, z = u[inside], v[inside], pc[inside, 2]
    d = depth[v, u]
    visible = (d <= 0) | (z <= d + tolerance)
    pad = splat + 2
    x0, y0 = max(u.min() - pad, 0), max(v.min() - pad, 0)
    x1, y1 = min(u.max() + pad + 1, W), min(v.max() + pad + 1, H)
    whole = np.zeros((y1 - y0, x1 - x0), bool)
    seen = np.zeros_like(whole)
    whole[v - y0, u - x0] = True
    seen[v[visible] - y0, u[visible] - x0] = True
    # close the gaps between projected samples: dilate, then erode a little less
    whole = _erode(_shift_or(whole, splat), splat - 1)
    seen = _erode(_shift_or(seen, splat), splat - 1) & whole
    return y0, x0, whole, seen


def draw_poses(background: np.ndarray, items: Sequence[Drawn], depth: np.ndarray, K: np.ndarray, T_w2c: np.ndarray,
               visible_tolerance: float = 0.005, splat: int = 2, alpha: float = 0.45):
    """RGB uint8 (H, W, 3) with every item drawn over `background` (see the module docstring) and
    the label anchors [(x, y, label, colour)] for the caller's text."""
    canvas = background.astype(np.float64).copy()
    outlines, anchors = [], []
    for item in items:
        s = _silhouettes(item, depth, K, T_w2c, visible_tolerance, splat)
        if s is None:
            continue
        y0, x0, whole, seen = s
        h, w = whole.shape
        region = canvas[y0:y0 + h, x0:x0 + w]
        colour = np.asarray(item.colour, np.float64)
        region[seen] = (1 - alpha) * region[seen] + alpha * colour
        outlines.append((y0, x0, whole & ~_erode(whole, 1), colour))
        ys, xs = np.nonzero(whole)
        anchors.append((x0 + int(xs.mean()), y0 + int(ys.min()), item.label, item.colour))
    for y0, x0, edge, colour in outlines:  # outlines last, so no fill covers one
        h, w = edge.shape
        canvas[y0:y0 + h, x0:x0 + w][edge] = colour
    return np.clip(canvas, 0, 255).astype(np.uint8), anchors


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def place_labels(anchors, sizes, bounds, step: int = 3, tries: int = 12) -> list:
    """Top-left corners of label boxes: each centred above its anchor (x, y), moved up or down in
    steps of a third of its height until it overlaps no box placed before it (the last try is
    kept when every one overlaps). sizes: (w, h) per label; bounds: (W, H) of the panel."""
    placed, out = [], []
    W, H = bounds
    for (x, y), (w, h) in zip(anchors, sizes):
        x0 = int(min(max(x - w // 2, 0), max(W - w, 0)))
        box = None
        for k in range(tries):
            dy = (k + 1) // 2 * (h // step + 1) * (-1 if k % 2 else 1)
            y0 = int(min(max(y - h - 2 + dy, 0), max(H - h, 0)))
            box = (x0, y0, x0 + w, y0 + h)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in placed):
                break
        placed.append(box)
        out.append(box[:2])
    return out


def _text(draw, xy, text, font, fill, shadow=(0, 0, 0)):
    x, y = xy
    draw.text((x + 1, y + 1), text, font=font, fill=shadow)
    draw.text((x, y), text, font=font, fill=fill)


def overlay_image(depth: np.ndarray, K: np.ndarray, T_w2c: np.ndarray, estimates: Sequence[Drawn],
                  ground_truth: Sequence[Drawn], title_lines: Sequence[str], panel_titles: Sequence[str],
                  legend_lines: Sequence[str], panel_width: int = PANEL_WIDTH, visible_tolerance: float = 0.005):
    """The two-panel picture (a PIL image) of the reference view `depth` (H, W) metres with
    intrinsics K and extrinsics T_w2c; the panels are drawn at `panel_width` pixels wide."""
    from PIL import Image, ImageDraw

    depth, K = crop_to_depth(depth, K)
    H, W = depth.shape
    scale = panel_width / W
    pw, ph = panel_width, int(round(H * scale))
    # the panel's camera: the reference camera with its image scaled (pixel centres stay centres)
    S = np.array([[scale, 0, 0.5 * (scale - 1)], [0, scale, 0.5 * (scale - 1)], [0, 0, 1.0]])
    K_panel = S @ K
    ys = np.minimum(((np.arange(ph) + 0.5) / scale).astype(np.int64), H - 1)
    xs = np.minimum(((np.arange(pw) + 0.5) / scale).astype(np.int64), W - 1)
    depth_panel = depth[ys[:, None], xs[None, :]]  # nearest: no depth mixed across edges
    grey = Image.fromarray((255 * shade_depth(depth)).astype(np.uint8)).resize((pw, ph), Image.BILINEAR)
    background = np.repeat(np.asarray(grey)[..., None], 3, axis=2)

    font, small = _font(15), _font(12)
    gap, margin = 10, 10
    title_h = 8 + 20 * len(title_lines)
    head_h = 22
    legend_h = 6 + 17 * len(legend_lines)
    canvas = Image.new("RGB", (2 * pw + gap + 2 * margin, title_h + head_h + ph + legend_h + 8), (18, 18, 22))
    draw = ImageDraw.Draw(canvas)
    for k, line in enumerate(title_lines):
        _text(draw, (margin, 6 + 20 * k), line, font, (240, 240, 240))
    top = title_h + head_h
    for p, (items, name) in enumerate(((estimates, panel_titles[0]), (ground_truth, panel_titles[1]))):
        rgb, anchors = draw_poses(background, items, depth_panel, K_panel, T_w2c, visible_tolerance)
        x_off = margin + p * (pw + gap)
        _text(draw, (x_off, title_h + 3), name, font, (225, 225, 225))
        # labels on dark, half-transparent boxes, moved apart where they would overlap
        anchors = [a for a in anchors if a[2]]
        sizes = [(b[2] - b[0] + 4, b[3] - b[1] + 3) for b in (draw.textbbox((0, 0), a[2], font=small) for a in anchors)]
        panel = Image.fromarray(rgb).convert("RGBA")
        boxes = Image.new("RGBA", panel.size, (0, 0, 0, 0))
        box_draw = ImageDraw.Draw(boxes)
        corners = place_labels([(x, y) for x, y, _, _ in anchors], sizes, panel.size)
        for (x, y), (w, h) in zip(corners, sizes):
            box_draw.rectangle([x, y, x + w - 1, y + h - 1], fill=(0, 0, 0, 150))
        panel = Image.alpha_composite(panel, boxes).convert("RGB")
        canvas.paste(panel, (x_off, top))
        for (x, y), (_, _, label, colour) in zip(corners, anchors):
            draw.text((x_off + x + 2, top + y), label, font=small, fill=tuple(colour))
    for k, line in enumerate(legend_lines):
        _text(draw, (margin, top + ph + 6 + 17 * k), line, small, (200, 200, 200))
    return canvas


def save_png(image, path) -> None:
    """A PIL image as PNG, written atomically."""
    from .data.synth import write_png_rgb

    write_png_rgb(path, np.asarray(image.convert("RGB")))
