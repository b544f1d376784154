"""Benchmark: SubMConv3d (k3) on surface-like voxel sets, this engine against its anchors.

Scenes are generated analytically (no other module needed): a bin with objects voxelized at
2 mm (about 220k voxels) and 1.25 mm, and a shell of random spheres of about 1M voxels. For
every scene, channel count (C -> C) and dtype it reports, in one run on one device:
  map       building the submanifold kernel map (neighbour tables; "+pairs" adds the per-offset
            pair lists the gather_mm algorithm runs on)
  fwd / fwd+bwd with the map cached, and fwd with the map rebuilt every call
for each algorithm of this engine (--algos), a plain torch reference on the same pairs
(index_select, mm, index_add_ per offset) and, where installed, spconv (its CPU build, one
thread as it must run) and spconv-triton (CUDA; imported as spconv_triton). float32 runs with
TF32 off on every side; float16 runs on CUDA only.

  python benchmarks/bench_sparse_conv.py --device cuda            # every variant, all scenes
  python benchmarks/bench_sparse_conv.py --device cpu --scenes bin2mm --channels 16,64
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np
import torch

from sdt6d_warp import _arrays
from sdt6d_warp.sparse import conv_config
from sdt6d_warp.sparse.conv_tiles import tile_tables
from sdt6d_warp.sparse.functional import ALGORITHMS, sparse_conv
from sdt6d_warp.sparse.kernel_map import build_subm_map
from _common import device_name  # noqa: E402


# ---------------------------------------------------------------------------------------------
# scenes
def _plane(origin, u, v, len_u, len_v, step):
    a, b = np.meshgrid(np.arange(0.0, len_u, step), np.arange(0.0, len_v, step), indexing="ij")
    return origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v


def _sphere(centre, radius, step):
    n = int(4 * math.pi * radius * radius / (step * step)) + 1
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return centre + radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def _voxels(points, voxel):
    v = np.floor(points / voxel).astype(np.int64)
    v -= v.min(0) - 1
    keys = np.unique((v[:, 0] << 40) | (v[:, 1] << 20) | v[:, 2])
    return np.stack([keys >> 40, (keys >> 20) & 0xFFFFF, keys & 0xFFFFF], 1)


def bin_scene(voxel: float) -> np.ndarray:
    """Floor and four walls of a 0.5 x 0.35 x 0.15 m bin with 48 spheres inside, as voxels."""
    rng = np.random.default_rng(0)
    step = voxel * 0.4
    length, width, height = 0.5, 0.35, 0.15
    ex, ey, ez = np.eye(3)
    parts = [_plane(np.zeros(3), ex, ey, length, width, step), _plane(np.zeros(3), ex, ez, length, height, step),
             _plane(width * ey, ex, ez, length, height, step), _plane(np.zeros(3), ey, ez, width, height, step),
             _plane(length * ex, ey, ez, width, height, step)]
    for _ in range(48):
        r = rng.uniform(0.015, 0.035)
        c = np.array([rng.uniform(r, length - r), rng.uniform(r, width - r), r + rng.uniform(0.0, 0.08)])
        parts.append(_sphere(c, r, step))
    return _voxels(np.concatenate(parts), voxel)


def sphere_shell_scene(target: int = 1_000_000, voxel: float = 0.002) -> np.ndarray:
    """Surfaces of random spheres in a 1 m cube at 2 mm, cut to `target` voxels."""
    rng = np.random.default_rng(1)
    parts, count = [], 0
    while count < target:
        r = rng.uniform(0.02, 0.08)
        parts.append(_sphere(rng.uniform(0.1, 0.9, 3), r, voxel * 0.4))
        count += int(1.3 * 4 * math.pi * r * r / voxel ** 2)
    vox = _voxels(np.concatenate(parts), voxel)
    while len(vox) < target:  # the estimate fell short: add spheres until it does not
        parts.append(_sphere(rng.uniform(0.1, 0.9, 3), 0.05, voxel * 0.4))
        vox = _voxels(np.concatenate(parts), voxel)
    return vox[np.sort(rng.choice(len(vox), target, replace=False))]


SCENES = {
    "bin4mm": lambda: bin_scene(0.004),  # a quick smoke test, not in the default list
    "bin2mm": lambda: bin_scene(0.002),
    "bin1.25mm": lambda: bin_scene(0.00125),
    "shell1m": lambda: sphere_shell_scene(),
}


# ---------------------------------------------------------------------------------------------
# timing
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(torch.device(device))


def timed(fn, device: str, warmup: int, reps: int) -> float:
    """Median wall time of fn() in milliseconds, synchronised around every call."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


# ---------------------------------------------------------------------------------------------
# anchors
def torch_reference(x, w, bias, pair_in, pair_out, offsets):
    """Per-offset index_select -> mm -> index_add_, differentiable by torch autograd."""
    cout, kv, cin = w.shape[0], w.shape[1] * w.shape[2] * w.shape[3], w.shape[4]
    w_k = w.reshape(cout, kv, cin)
    out = x.new_zeros((x.shape[0], cout)) + bias
    for k in range(kv):
        s, e = offsets[k], offsets[k + 1]
        if e > s:
            out.index_add_(0, pair_out[s:e], x.index_select(0, pair_in[s:e]) @ w_k[:, k, :].t())
    return out


def load_spconv(device: str):
    """The installed spconv-compatible packages usable on `device`: [(label, module)]."""
    found = []
    if device.startswith("cuda"):
        try:
            import spconv_triton.pytorch as spt
            import spconv_triton
            spconv_triton.constants.SPCONV_ALLOW_TF32 = False
            found.append(("spconv-triton", spt))
        except ImportError as e:
            print(f"# spconv-triton not installed ({e}); skipped")
    try:
        import spconv.pytorch as sp
        from spconv import constants as spc
        cpu_only = getattr(spc, "CPU_ONLY_BUILD", False) or not torch.cuda.is_available()
        if device == "cpu" or not cpu_only:
            found.append(("spconv" if device == "cpu" else "spconv(cuda)", sp))
        else:
            print("# spconv is a CPU-only build; skipped on CUDA")
    except ImportError as e:
        print(f"# spconv not installed ({e}); skipped")
    return found


class _OneThread:
    """spconv's CPU kernels need one torch thread (with more they return wrong sums)."""

    def __init__(self, active: bool):
        self.active = active

    def __enter__(self):
        if self.active:
            self.threads = torch.get_num_threads()
            torch.set_num_threads(1)

    def __exit__(self, *exc):
        if self.active:
            torch.set_num_threads(self.threads)


def _patch_spconv_stream() -> None:
    # spconv's backward asks torch.cuda for the current stream even on the CPU
    if not torch.cuda.is_available():
        try:
            import spconv.pytorch.cppcore as cppcore
            import spconv.pytorch.ops as ops
            cppcore.get_current_stream = lambda: 0
            ops.get_current_stream = lambda: 0
        except ImportError:
            pass


# ---------------------------------------------------------------------------------------------
def run_scene(name, coords, args, device, anchors, rows):
    dev = torch.device(device)
    indices = torch.zeros((len(coords), 4), dtype=torch.int32)
    indices[:, 1:] = torch.from_numpy(coords.astype(np.int32))
    indices = indices.to(dev)
    shape = [int(s) + 2 for s in coords.max(0)]
    n = len(coords)
    kmap = build_subm_map(indices, shape, 1, 3)
    pl = kmap.pairs(positions=True)
    pairs_per_site = pl.offsets[-1] / max(1, n)
    tile_m = conv_config.current().tile_m
    _, tile_mask, _ = tile_tables(kmap, kmap.nbr_out, tile_m)
    print(f"\n## {name}: {n} voxels, grid {shape}, {pairs_per_site:.2f} neighbours per voxel (k=3); "
          f"warp_tiles runs {float(tile_mask.float().mean()) * 27:.2f} of 27 offsets per {tile_m}-row tile")
    w_, r_ = args.warmup, args.reps
    t_map = timed(lambda: build_subm_map(indices, shape, 1, 3), device, w_, r_)
    t_pairs = timed(lambda: build_subm_map(indices, shape, 1, 3).pairs(), device, w_, r_)
    t_pos = timed(lambda: build_subm_map(indices, shape, 1, 3).pairs(positions=True), device, w_, r_)
    rows.append((name, n, "-", "-", "map build", "sdt6d-warp", t_map, float("nan"), float("nan")))
    rows.append((name, n, "-", "-", "map+pairs build", "sdt6d-warp", t_pairs, float("nan"), float("nan")))
    rows.append((name, n, "-", "-", "map+pairs+positions build", "sdt6d-warp", t_pos, float("nan"), float("nan")))

    def map_and_tiles():
        m = build_subm_map(indices, shape, 1, 3)
        return _tile_tables(m, m.nbr_out), _tile_tables(m, m.nbr_in)
    t_tiles = timed(map_and_tiles, device, w_, r_)
    rows.append((name, n, "-", "-", "map+tile tables build", "sdt6d-warp", t_tiles, float("nan"), float("nan")))
    print(f"map build {t_map:.3f} ms; with pair lists (offset_loop) {t_pairs:.3f} ms; with pair positions "
          f"(gather_mm) {t_pos:.3f} ms; with warp_tiles tables {t_tiles:.3f} ms")
    pair_in, pair_out = pl.pair_in.long(), pl.pair_out.long()
    g = torch.Generator().manual_seed(0)
    for dtype_name in args.dtypes:
        dtype = {"fp32": torch.float32, "fp16": torch.float16}[dtype_name]
        if dtype == torch.float16 and not device.startswith("cuda"):
            continue
        for c in args.channels:
            x = torch.randn(n, c, generator=g).to(dev, dtype).requires_grad_(True)
            w = (torch.randn(c, 3, 3, 3, c, generator=g) / math.sqrt(27 * c)).to(dev, dtype).requires_grad_(True)
            b = torch.randn(c, generator=g).to(dev, dtype).requires_grad_(True)
            grad = torch.randn(n, c, generator=g).to(dev, dtype)

            def record(label, fwd, fwd_bwd, rebuilt, threads=False):
                try:
                    with _OneThread(threads):
                        tf = timed(fwd, device, w_, r_)
                        tfb = timed(fwd_bwd, device, w_, r_)
                        tr = timed(rebuilt, device, w_, r_) if rebuilt is not None else float("nan")
                except Exception as e:  # one failing variant must not hide the others' figures
                    print(f"{dtype_name} C={c:<4d} {label:<30s} FAILED: {type(e).__name__}: {e}", flush=True)
                    return
                rows.append((name, n, dtype_name, c, "SubM k3", label, tf, tfb, tr))
                print(f"{dtype_name} C={c:<4d} {label:<30s} fwd {tf:10.3f} ms   fwd+bwd {tfb:10.3f} ms   "
                      f"fwd, map rebuilt {tr:10.3f} ms", flush=True)

            variants = [(a, None) for a in args.algos if a != "warp_tiles"]
            if "warp_tiles" in args.algos:
                variants += [("warp_tiles", cfg) for cfg in args.tile_configs]
            for algo, cfg in variants:
                def fwd(algo=algo):
                    return sparse_conv(x, w, b, kmap, algo=algo)

                def fwd_bwd(algo=algo):
                    return torch.autograd.grad(sparse_conv(x, w, b, kmap, algo=algo), (x, w, b), grad)

                def rebuilt(algo=algo):
                    m = build_subm_map(indices, shape, 1, 3)
                    return sparse_conv(x, w, b, m, algo=algo)
                label = f"sdt6d-warp {algo}"
                if cfg is not None:  # tile rows x threads per block (x input-channel step) of warp_tiles
                    conv_config.configure(tile_m=cfg[0], tile_block_dim=cfg[1],
                                          tile_k_max=cfg[2] if len(cfg) > 2 else 32)
                    label += " " + "x".join(map(str, cfg))
                record(label, fwd, fwd_bwd, rebuilt)

            if "torch" in args.anchors:
                offsets = pl.offsets
                record("torch reference",
                       lambda: torch_reference(x, w, b, pair_in, pair_out, offsets),
                       lambda: torch.autograd.grad(torch_reference(x, w, b, pair_in, pair_out, offsets), (x, w, b),
                                                   grad), None)
            for label, sp in anchors:
                if label.split("(")[0] not in args.anchors:
                    continue
                module = sp.SubMConv3d(c, c, 3, indice_key="subm", bias=True).to(dev, dtype)
                with torch.no_grad():
                    module.weight.copy_(w)
                    module.bias.copy_(b)
                one_thread = device == "cpu"
                with _OneThread(one_thread):
                    first = module(sp.SparseConvTensor(x, indices, shape, 1))
                cached = dict(first.indice_dict)

                def sp_tensor(cache):
                    t = sp.SparseConvTensor(x, indices, shape, 1)
                    if cache:
                        t.indice_dict = dict(cached)
                    return t

                def sp_fwd_bwd():
                    y = module(sp_tensor(True)).features
                    return torch.autograd.grad(y, (x, module.weight, module.bias), grad)
                record(label, lambda: module(sp_tensor(True)), sp_fwd_bwd, lambda: module(sp_tensor(False)),
                       threads=one_thread)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--scenes", default="bin2mm,bin1.25mm,shell1m", help=f"comma list of {list(SCENES)}")
    p.add_argument("--channels", default="16,64,128")
    p.add_argument("--dtypes", default="fp32,fp16", help="fp32 and/or fp16 (fp16 on CUDA only)")
    p.add_argument("--algos", default=None,
                   help=f"comma list of {list(ALGORITHMS)} (default: all; warp_tiles only on CUDA, its CPU path is slow)")
    p.add_argument("--anchors", default="torch,spconv,spconv-triton")
    p.add_argument("--tile-configs", default="64x128,128x256",
                   help="warp_tiles variants as TILE_M x block_dim [x max channel step], comma separated "
                        "(e.g. 32x64,64x128,64x128x64,128x256); each compiles its own kernels")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch threads for this engine and torch (CPU)")
    args = p.parse_args(argv)
    device = _arrays.normalize_device(args.device) if args.device != "cpu" else "cpu"
    cuda = device.startswith("cuda")
    args.channels = [int(c) for c in args.channels.split(",")]
    args.dtypes = args.dtypes.split(",")
    args.algos = args.algos.split(",") if args.algos else [a for a in ALGORITHMS if cuda or a != "warp_tiles"]
    for a in args.algos:
        if a not in ALGORITHMS:
            p.error(f"--algos: {a!r} is not one of {ALGORITHMS}")
    args.anchors = args.anchors.split(",")
    args.tile_configs = [tuple(int(v) for v in cfg.split("x")) for cfg in args.tile_configs.split(",")]
    args.warmup = args.warmup if args.warmup is not None else (5 if cuda else 1)
    args.reps = args.reps if args.reps is not None else (20 if cuda else 3)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    _patch_spconv_stream()
    import warp as wp
    print(f"# sdt6d-warp sparse conv benchmark, {time.strftime('%Y-%m-%d')}")
    print(f"# device: {device_name(device)} ({device}); torch {torch.__version__}, warp {wp.__version__}, "
          f"torch threads {torch.get_num_threads()}; TF32 off; median of {args.reps} after {args.warmup} warm-up")
    anchors = load_spconv(device) if any(a.startswith("spconv") for a in args.anchors) else []
    rows: list = []
    for name in args.scenes.split(","):
        if name not in SCENES:
            p.error(f"--scenes: {name!r} is not one of {list(SCENES)}")
        run_scene(name, SCENES[name](), args, device, anchors, rows)
    print("\n| scene | voxels | dtype | C | op | implementation | fwd ms | fwd+bwd ms | fwd, map rebuilt ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
