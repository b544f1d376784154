"""Benchmark of the sparse bookkeeping ops (sdt6d_warp.sparse.ops) against plain torch.

Scene: points sampled on the surfaces of boxes and spheres in a 0.6 m bin (world coordinates
negative and positive), like the fused multi-view clouds of SDT-6D. Timed, each side by side with
its anchor, in one run on one device:
  voxelize          2 mm grid, phi + centroid-offset features   vs torch.unique(return_inverse) +
                                                                   index_add_, and (CPU, where
                                                                   installed) spconv's PointToVoxel
  coarsen x10       mean pooling, forward and forward+backward   vs torch.unique + index_add_
  lift              half of the coarse voxels kept               vs torch.searchsorted on sorted keys
  window_partition  window 8                                     vs torch.unique + stable argsort

Usage: python benchmarks/bench_sparse_ops.py --device cpu|cuda:0 [--points N] [--repeats R]
Warp's CPU backend runs kernels on one thread; torch is limited to --threads (default 1) so the
two sides use the same number of cores. CUDA times are synchronised around each region.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from sdt6d_warp.sparse import coarsen, lift, voxelize, window_partition
from _common import device_name  # noqa: E402


def bin_scene(n: int, seed: int = 0) -> np.ndarray:
    """n points on 24 boxes and 16 spheres, uniformly over the surface area (metres)."""
    rng = np.random.default_rng(seed)
    per = n // 40
    parts = []
    for _ in range(24):
        centre = rng.uniform([-0.3, -0.2, -0.1], [0.3, 0.2, 0.1])
        half = rng.uniform(0.01, 0.05, 3)
        face = rng.integers(0, 3, per)
        sign = rng.choice([-1.0, 1.0], per)
        p = rng.uniform(-1, 1, (per, 3)) * half
        p[np.arange(per), face] = sign * half[face]
        parts.append(centre + p)
    for _ in range(16):
        centre = rng.uniform([-0.3, -0.2, -0.1], [0.3, 0.2, 0.1])
        d = rng.normal(size=(per, 3))
        parts.append(centre + rng.uniform(0.01, 0.04) * d / np.linalg.norm(d, axis=1, keepdims=True))
    pts = np.concatenate(parts)
    return pts[: n] if len(pts) >= n else np.concatenate([pts, pts[: n - len(pts)]])


def timed(fn, device: str, repeats: int) -> float:
    """Median wall time in ms after one warm-up call."""
    sync = (lambda: torch.cuda.synchronize(torch.device(device))) if device.startswith("cuda") else (lambda: None)
    fn()
    sync()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def pack(b, xyz):
    return (b.long() << 54) | (xyz[:, 0].long() << 36) | (xyz[:, 1].long() << 18) | xyz[:, 2].long()


def torch_voxelize(points, phi, vs):
    origin = torch.floor(points.min(0).values / vs) * vs
    sites = torch.floor((points - origin) / vs).long()
    keys, inverse, counts = torch.unique(pack(torch.zeros_like(sites[:, 0]), sites), return_inverse=True,
                                         return_counts=True)
    sums = torch.zeros((keys.shape[0], 4), dtype=points.dtype, device=points.device)
    sums.index_add_(0, inverse, torch.cat([phi, points], 1))
    return keys, inverse, sums / counts[:, None]


def torch_coarsen(indices, features, factor):
    keys, inverse, counts = torch.unique(pack(indices[:, 0], torch.div(indices[:, 1:], factor, rounding_mode="floor")),
                                         return_inverse=True, return_counts=True)
    out = torch.zeros((keys.shape[0], features.shape[1]), dtype=features.dtype, device=features.device)
    return out.index_add(0, inverse, features) / counts[:, None], inverse


def torch_lift(fine_indices, coarse_keys_sorted, keep, factor):
    parent_keys = pack(fine_indices[:, 0], torch.div(fine_indices[:, 1:], factor, rounding_mode="floor"))
    pos = torch.searchsorted(coarse_keys_sorted, parent_keys).clamp(max=coarse_keys_sorted.shape[0] - 1)
    hit = (coarse_keys_sorted[pos] == parent_keys) & keep[pos]
    selected = torch.nonzero(hit).flatten()
    return selected, pos[selected]


def torch_windows(indices, window):
    keys, inverse, counts = torch.unique(pack(indices[:, 0], torch.div(indices[:, 1:], window, rounding_mode="floor")),
                                         return_inverse=True, return_counts=True)
    order = torch.argsort(inverse, stable=True)
    return inverse, order, torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--voxel", type=float, default=0.002)
    ap.add_argument("--channels", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (Warp's CPU backend uses one)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev, r = args.device, args.repeats
    print(f"device: {device_name(dev)}; torch threads {torch.get_num_threads()}; torch {torch.__version__}")

    points = torch.tensor(bin_scene(args.points), dtype=torch.float32, device=dev)
    phi = torch.rand((points.shape[0], 1), device=dev) * 2 - 1
    vs = args.voxel
    fine, _, _ = voxelize(points, phi, vs, centroid_offset=True)
    print(f"scene: {points.shape[0]} points -> {len(fine)} voxels at {vs * 1e3:g} mm, spatial_shape {fine.spatial_shape}")
    rows = []

    rows.append(("voxelize (phi + centroid offset)", timed(lambda: voxelize(points, phi, vs, centroid_offset=True), dev, r),
                 "torch unique+index_add", timed(lambda: torch_voxelize(points.double(), phi.double(), vs), dev, r)))
    if not dev.startswith("cuda"):
        try:
            from spconv.pytorch.utils import PointToVoxel
            lo = points.min(0).values.tolist()
            hi = (points.max(0).values + vs).tolist()
            gen = PointToVoxel(vsize_xyz=[vs] * 3, coors_range_xyz=lo + hi, num_point_features=4,
                               max_num_voxels=len(fine), max_num_points_per_voxel=32, device=torch.device(dev))
            feats = torch.cat([points, phi], 1)
            rows.append(("", float("nan"), "spconv PointToVoxel (binning only)", timed(lambda: gen(feats), dev, r)))
        except ImportError:
            print("note: spconv not installed, its PointToVoxel anchor skipped")

    x = fine.replace_feature(torch.randn((len(fine), args.channels), device=dev))
    rows.append((f"coarsen x10 mean fwd C={args.channels}", timed(lambda: coarsen(x, 10), dev, r),
                 "torch unique+index_add", timed(lambda: torch_coarsen(x.indices, x.features, 10), dev, r)))
    xg = x.features.clone().requires_grad_(True)

    def ours_fb():
        coarsen(x.replace_feature(xg), 10)[0].features.sum().backward()

    def torch_fb():
        torch_coarsen(x.indices, xg, 10)[0].sum().backward()

    rows.append((f"coarsen x10 mean fwd+bwd C={args.channels}", timed(ours_fb, dev, r), "torch unique+index_add",
                 timed(torch_fb, dev, r)))

    coarse, _ = coarsen(x, 10)
    keep = torch.arange(len(coarse), device=dev) % 2 == 0
    coarse_keys = pack(coarse.indices[:, 0], coarse.indices[:, 1:])  # coarsen's output is key-sorted
    mine = lift(x, coarse, keep, 10)
    ref = torch_lift(x.indices, coarse_keys, keep, 10)
    assert torch.equal(mine[0], ref[0]) and torch.equal(mine[1], ref[1]), "lift disagrees with the torch reference"
    rows.append((f"lift ({len(coarse)} coarse, half kept)", timed(lambda: lift(x, coarse, keep, 10), dev, r),
                 "torch searchsorted", timed(lambda: torch_lift(x.indices, coarse_keys, keep, 10), dev, r)))

    w = window_partition(x, 8)
    ref_w = torch_windows(x.indices, 8)
    assert torch.equal(w.window_id, ref_w[0]) and torch.equal(w.order, ref_w[1]), "windows disagree with torch"
    rows.append((f"window_partition 8 ({w.num_windows} windows)", timed(lambda: window_partition(x, 8), dev, r),
                 "torch unique+argsort", timed(lambda: torch_windows(x.indices, 8), dev, r)))

    print(f"{'op':44s} {'sdt6d_warp ms':>14s}   {'anchor':36s} {'anchor ms':>10s}")
    for name, ours, anchor, theirs in rows:
        ours_s = "" if np.isnan(ours) else f"{ours:14.2f}"
        print(f"{name:44s} {ours_s:>14s}   {anchor:36s} {theirs:10.2f}")


if __name__ == "__main__":
    main()
