"""`sdt6d demo`: render a small multi-view bin scene, fuse it into a sparse TSDF, write PLY + PNG.

The scene is sdt6d_warp.data.bin_scene's: an open box (a floor and four walls) holding a few
simple solids (boxes, cylinders, spheres from trimesh) resting on its floor, seen by cameras on a
ring above it, all looking at the bin's centre. Depth is ray-cast with sdt6d_warp.data.render, fused with SparseTSDF.integrate_views
(band activation, so the extracted surface has no gaps at block borders), and the surface is
extracted at the TSDF's zero crossings. Outputs, in --out:

  fused.ply   the extracted surface points with their normals (binary PLY, float32)
  demo.png    the depth images beside a point-splat rendering of the fused surface, coloured
              by normal direction

World frame: metres, z up, the bin's floor at z = 0 centred on the origin.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes
from .data.bin_scene import BIN_SIZE, build_bin_scene, ring_cameras


def write_ply(path: Path, points: np.ndarray, normals: np.ndarray) -> None:
    """Binary little-endian PLY with float32 x y z nx ny nz, written to a temp name and renamed."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\nend_header\n"
    ).encode("ascii")
    body = np.concatenate([points, normals], axis=1).astype("<f4").tobytes()
    atomic_write_bytes(path, header + body)


# ---------------------------------------------------------------------------------------------
# picture
# ---------------------------------------------------------------------------------------------
def _colourise_depth(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Near = warm, far = cool; no-hit pixels black."""
    valid = depth > 0
    x = np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    # a short perceptual-ish ramp: yellow -> orange -> magenta -> blue
    stops = np.array([[253, 231, 37], [245, 135, 48], [204, 71, 120], [126, 3, 168], [13, 8, 135]], dtype=np.float64)
    pos = x * (len(stops) - 1)
    i = np.clip(np.floor(pos).astype(int), 0, len(stops) - 2)
    frac = (pos - i)[..., None]
    rgb = stops[i] * (1 - frac) + stops[i + 1] * frac
    rgb[~valid] = 0
    return rgb.astype(np.uint8)


def splat_points(points: np.ndarray, normals: np.ndarray, K: np.ndarray, T_w2c: np.ndarray, width: int,
                 height: int, radius: int = 1) -> np.ndarray:
    """Render points as small z-buffered squares, coloured by normal and shaded by a headlight."""
    img = np.full((height, width, 3), 24, dtype=np.uint8)
    if len(points) == 0:
        return img
    pc = points @ T_w2c[:3, :3].T + T_w2c[:3, 3]
    z = pc[:, 2]
    ok = z > 1e-6
    pc, z, nrm = pc[ok], z[ok], normals[ok]
    u = np.round(K[0, 0] * pc[:, 0] / z + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * pc[:, 1] / z + K[1, 2]).astype(np.int64)
    n_cam = nrm @ T_w2c[:3, :3].T
    view_dir = -pc / np.linalg.norm(pc, axis=1, keepdims=True)
    shade = np.clip(np.abs(np.sum(n_cam * view_dir, axis=1)), 0.0, 1.0)
    base = 0.5 * (nrm + 1.0)
    colour = (255 * base * (0.35 + 0.65 * shade[:, None])).clip(0, 255).astype(np.uint8)
    zbuf = np.full(height * width, np.inf)
    order = np.argsort(-z)  # far first, so nearer points overwrite
    for du in range(-radius, radius + 1):
        for dv in range(-radius, radius + 1):
            uu, vv = u[order] + du, v[order] + dv
            inside = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
            idx = vv[inside] * width + uu[inside]
            zz = z[order][inside]
            cc = colour[order][inside]
            # later (nearer) writes win within one pass; keep the nearest across passes
            closer = zz < zbuf[idx]
            idx, zz, cc = idx[closer], zz[closer], cc[closer]
            zbuf[idx] = zz
            img.reshape(-1, 3)[idx] = cc
    return img


def make_picture(depths: list, points: np.ndarray, normals: np.ndarray, K_view: np.ndarray,
                 T_view: np.ndarray, size: tuple, title_lines: list) -> "object":
    from PIL import Image, ImageDraw

    W, H = size
    n = len(depths)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    thumb_w = W // cols
    thumb_h = int(round(thumb_w * depths[0].shape[0] / depths[0].shape[1]))
    grid_h = rows * thumb_h
    panel_h = max(grid_h, H)
    header = 22 * len(title_lines) + 12
    canvas = Image.new("RGB", (W * 2 + 12, panel_h + header + 24), (16, 16, 16))
    draw = ImageDraw.Draw(canvas)
    for k, line in enumerate(title_lines):
        draw.text((10, 8 + 22 * k), line, fill=(235, 235, 235))
    valid = np.concatenate([d[d > 0] for d in depths]) if any((d > 0).any() for d in depths) else np.array([0.0, 1.0])
    lo, hi = np.percentile(valid, 1), np.percentile(valid, 99)
    for i, d in enumerate(depths):
        im = Image.fromarray(_colourise_depth(d, lo, hi)).resize((thumb_w - 4, thumb_h - 4), Image.BILINEAR)
        x0, y0 = (i % cols) * thumb_w + 2, header + (i // cols) * thumb_h + 2
        canvas.paste(im, (x0, y0))
        draw.text((x0 + 6, y0 + 4), f"depth view {i}", fill=(255, 255, 255))
    render = splat_points(points, normals, K_view, T_view, W, H)
    canvas.paste(Image.fromarray(render), (W + 12, header))
    draw.text((W + 18, header + 4), "fused TSDF surface (colour = normal)", fill=(255, 255, 255))
    draw.text((10, panel_h + header + 4), f"depth {lo:.3f} m (yellow) .. {hi:.3f} m (blue); black = no return",
              fill=(200, 200, 200))
    return canvas


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output folder (created if missing)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    parser.add_argument("--views", type=int, default=4, help="number of cameras (default 4)")
    parser.add_argument("--voxel-size", type=float, default=0.002, help="TSDF voxel size in metres (default 0.002)")
    parser.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    parser.add_argument("--height", type=int, default=512, help="image height in pixels (default 512)")
    parser.add_argument("--trunc", type=float, default=0.016,
                        help="TSDF truncation distance in metres (default 0.016, 8 voxels of 2 mm)")
    parser.add_argument("--objects", type=int, default=7, help="number of solids in the bin (default 7)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")


def run(args: argparse.Namespace) -> int:
    from . import _arrays
    from .data.render import MeshScene, render_depth
    from .tsdf import SparseTSDF

    if args.views < 1:
        raise SystemExit("--views must be at least 1")
    if not args.voxel_size > 0:
        raise SystemExit("--voxel-size must be positive (metres)")
    if not args.trunc >= args.voxel_size:
        raise SystemExit("--trunc must be at least one voxel (metres)")
    if args.width < 16 or args.height < 16:
        raise SystemExit("--width and --height must be at least 16 pixels")
    device = _arrays.normalize_device(args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timings = []

    def step(name, t0):
        dt = time.perf_counter() - t0
        timings.append((name, dt))
        print(f"  {name:<28s} {1000 * dt:9.1f} ms", flush=True)

    print(f"sdt6d demo: {args.views} views of {args.width}x{args.height}, voxel {1000 * args.voxel_size:g} mm, "
          f"device {device}")
    t0 = time.perf_counter()
    scene = build_bin_scene(args.seed, args.objects)
    mesh = MeshScene(scene.vertices, scene.faces, scene.face_instance, device=device)
    step(f"scene ({len(scene.names) - 1} solids, {len(scene.faces)} triangles)", t0)

    Ks, Ts = ring_cameras(args.views, args.width, args.height)
    t0 = time.perf_counter()
    depths, _instances = render_depth(mesh, Ks, Ts, [(args.width, args.height)] * args.views)
    step("ray-cast depth", t0)

    volume = SparseTSDF(args.voxel_size, block_resolution=8, trunc_voxels=args.trunc / args.voxel_size, activation="band",
                        initial_blocks=_blocks_for(args.voxel_size), device=device)
    stack = np.stack(depths)
    t0 = time.perf_counter()
    volume.integrate_views(stack, Ks, Ts, depth_scale=1.0, depth_max=2.0)
    step(f"TSDF fusion ({volume.num_blocks} blocks)", t0)

    t0 = time.perf_counter()
    points, normals = volume.extract_point_cloud(weight_threshold=1.0)
    step(f"surface extraction ({len(points)} points)", t0)

    t0 = time.perf_counter()
    write_ply(out / "fused.ply", points, normals)
    K_view, T_view = _overview_camera(640, 512)
    lines = [f"sdt6d demo: {args.views} ray-cast depth views ({args.width}x{args.height}) fused into a sparse TSDF",
             f"voxel {1000 * args.voxel_size:g} mm, truncation {1000 * args.trunc:g} mm, {volume.num_blocks} blocks "
             f"of 8^3, {len(points)} surface points"]
    picture = make_picture(depths, np.asarray(points), np.asarray(normals), K_view, T_view, (640, 512), lines)
    _save_png(picture, out / "demo.png")
    step("write fused.ply + demo.png", t0)
    total = sum(dt for _, dt in timings)
    print(f"  {'total':<28s} {1000 * total:9.1f} ms")
    print(f"wrote {out / 'fused.ply'} and {out / 'demo.png'}")
    print("(a first run's times include Warp's one-time kernel compilation; later runs load the "
          "kernels from its cache, $WARP_CACHE_PATH)")
    return 0


def _blocks_for(voxel_size: float) -> int:
    # the bin's surfaces with a +-8-voxel band, with room to spare: the volume starts this large
    # instead of growing to it during the timed fusion
    block = 8 * voxel_size
    area = 2.0 * (BIN_SIZE[0] + 0.1) * (BIN_SIZE[1] + 0.1)
    return int(min(max(6 * area / block ** 2, 4096), 1 << 20))


def _overview_camera(width: int, height: int):
    from .data.render import look_at

    f = 0.95 * width
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    T = look_at((0.42, -0.46, 0.48), (0.0, 0.0, 0.02))
    return K, T


def _save_png(image, path: Path) -> None:
    import io

    buf = io.BytesIO()
    image.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
