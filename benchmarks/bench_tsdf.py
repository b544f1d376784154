"""Multi-view TSDF fusion: sdt6d_warp.tsdf against Open3D's VoxelBlockGrid, same views, same run.

Scene: the demo's bin (sdt6d_warp.data.bin_scene.build_bin_scene), 4 ray-cast views of 1280x1024, 2 mm
voxels, blocks of 8^3, truncation 8 voxels. Timed region: fusing the 4 views (block allocation
included; the volume is reset, outside the timed region, between repetitions, and its buffers
are reused, as Open3D's grid is emptied between its repetitions); depth images already on the
device (host->device copy excluded). Open3D runs the views frame by frame
(compute_unique_block_coordinates + integrate, its documented loop, pixel stride 4 in its
activation), each view updating only the blocks it touches. Like with like is therefore this
module's `integrate` called once per view (Open3D's semantics), band activation at pixel stride
4: the ratio is taken from that row. `integrate_views` (the paper's semantics: every active block
updated with every view, in one launch) does different work and is a separate row, as is
surface activation (the paper's I(b)) at stride 1.

With --device cuda:N the same rows run on the GPU, plus an IPD-sized case (one 2064x1544 and
three 3840x2160 views, about 28 MP) rendered from the same scene. CUDA times are taken with
wp.synchronize_device around the call, after warm-up; medians.

  python benchmarks/bench_tsdf.py                 # CPU: this module and Open3D
  python benchmarks/bench_tsdf.py --device cuda:0 # adds the CUDA rows
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import warp as wp

from sdt6d_warp import _arrays
from sdt6d_warp.data.bin_scene import build_bin_scene, ring_cameras
from sdt6d_warp.data.render import MeshScene, render_depth
from sdt6d_warp.tsdf import SparseTSDF
from _common import cpu_name, device_name  # noqa: E402

VOXEL = 0.002


def render_views(sizes, device="cpu", seed=0):
    scene = build_bin_scene(seed)
    mesh = MeshScene(scene.vertices, scene.faces, scene.face_instance, device=device)
    Ks, Ts = [], []
    for i, (w, h) in enumerate(sizes):
        K, T = ring_cameras(len(sizes), w, h)
        Ks.append(K[i])
        Ts.append(T[i])
    depths, _ = render_depth(mesh, np.stack(Ks), np.stack(Ts), sizes)
    return depths, np.stack(Ks), np.stack(Ts)


def time_calls(fn, reps: int, sync=None, warmup: int = 2, before=None):
    for _ in range(warmup):
        if before:
            before()
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        if before:
            before()
        if sync:
            sync()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if sync:
            sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_ours(depths, Ks, Ts, device, activation, stride, reps, per_view=False, blocks=1 << 16):
    # room for every block from the start, so that no timed call grows the table
    vol = SparseTSDF(VOXEL, block_resolution=8, trunc_voxels=8.0, initial_blocks=blocks, device=device,
                     activation=activation, pixel_stride=stride)
    if device == "cpu":
        views = list(depths)
        images = np.stack(depths) if len({d.shape for d in depths}) == 1 else depths
    else:
        views = images = [wp.array(d, dtype=wp.float32, device=device) for d in depths]
        if len({d.shape for d in depths}) == 1:
            images = wp.array(np.stack(depths), dtype=wp.float32, device=device)

    def run():
        if per_view:  # Open3D's semantics: each view updates only the blocks it touches
            for img, K, T in zip(views, Ks, Ts):
                vol.integrate(img, K, T, depth_scale=1.0, depth_max=3.0)
        else:
            vol.integrate_views(images, Ks, Ts, depth_scale=1.0, depth_max=3.0)

    sync = None if device == "cpu" else (lambda: wp.synchronize_device(device))
    wall, cpu = time_calls(run, reps, sync, before=vol.reset)
    return wall, cpu, vol.num_blocks


def bench_open3d(depths, Ks, Ts, reps):
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    frames = [(o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))), o3c.Tensor(K), o3c.Tensor(T))
              for d, K, T in zip(depths, Ks, Ts)]
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=VOXEL, block_resolution=8, block_count=1 << 16, device=dev)
    state = {}

    def clear():
        # Open3D has no reset: erase every block, outside the timed region, so that each timed
        # call allocates its blocks again, as ours does after reset()
        table = grid.hashmap()
        if table.size():
            table.erase(table.key_tensor()[table.active_buf_indices()])

    def run():
        for img, K, T in frames:
            coords = grid.compute_unique_block_coordinates(img, K, T, 1.0, 3.0, 8.0)
            grid.integrate(coords, img, K, T, 1.0, 3.0, 8.0)
        state["blocks"] = grid.hashmap().size()

    for _ in range(2):
        clear()
        run()
    wall, cpu = [], []
    for _ in range(reps):
        clear()
        t0, c0 = time.perf_counter(), time.process_time()
        run()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), state["blocks"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu (default) or cuda:N: adds the CUDA rows")
    ap.add_argument("--reps", type=int, default=7, help="timed repetitions per row (median reported)")
    ap.add_argument("--no-ipd", action="store_true", help="skip the IPD-sized CUDA case")
    args = ap.parse_args()
    _arrays.init_warp()
    device = _arrays.normalize_device(args.device)

    sizes = [(1280, 1024)] * 4
    depths, Ks, Ts = render_views(sizes)
    valid = sum(int((d > 0).sum()) for d in depths)
    print(f"scene: demo bin, 4 views 1280x1024 ({valid / 1e6:.2f} M valid pixels), voxel {VOXEL * 1000:g} mm, "
          f"block 8^3, trunc 8 voxels")
    print(f"CPU: {cpu_name()}, {__import__('os').cpu_count()} logical cores")
    print(f"{'row':<58s} {'wall ms':>9s} {'cpu ms':>9s} {'blocks':>7s}")

    def row(name, wall, cpu, blocks):
        print(f"{name:<58s} {wall * 1e3:9.1f} {cpu * 1e3:9.1f} {blocks:7d}", flush=True)

    ours_band = bench_ours(depths, Ks, Ts, "cpu", "band", 4, args.reps, per_view=True)
    row("sdt6d_warp.tsdf CPU, integrate per view, band, stride 4", *ours_band)
    row("sdt6d_warp.tsdf CPU, integrate_views, band, stride 4", *bench_ours(depths, Ks, Ts, "cpu", "band", 4, args.reps))
    row("sdt6d_warp.tsdf CPU, integrate_views, surface, stride 1",
        *bench_ours(depths, Ks, Ts, "cpu", "surface", 1, args.reps))
    try:
        import open3d  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means no anchor
        print(f"Open3D not importable ({type(exc).__name__}: {exc}); its anchor row is skipped")
    else:
        wall, cpu, blocks = bench_open3d(depths, Ks, Ts, args.reps)
        row(f"Open3D {open3d.__version__} VoxelBlockGrid CPU, band, stride 4", wall, cpu, blocks)
        print(f"  ratio sdt6d_warp integrate per view / Open3D (band, stride 4, same semantics): "
              f"wall {ours_band[0] / wall:.2f}, cpu time {ours_band[1] / cpu:.2f}")

    if device.startswith("cuda"):
        name = device_name(device)
        row(f"sdt6d_warp.tsdf {name}, integrate per view, band, stride 4",
            *bench_ours(depths, Ks, Ts, device, "band", 4, args.reps, per_view=True))
        row(f"sdt6d_warp.tsdf {name}, integrate_views, band, stride 4",
            *bench_ours(depths, Ks, Ts, device, "band", 4, args.reps))
        row(f"sdt6d_warp.tsdf {name}, integrate_views, surface, stride 1",
            *bench_ours(depths, Ks, Ts, device, "surface", 1, args.reps))
        if not args.no_ipd:
            ipd_sizes = [(2064, 1544)] + [(3840, 2160)] * 3
            ipd_depths, ipd_K, ipd_T = render_views(ipd_sizes, device=device)
            mp = sum(w * h for w, h in ipd_sizes) / 1e6
            print(f"IPD-sized: one 2064x1544 + three 3840x2160 views ({mp:.1f} MP), same scene")
            row(f"sdt6d_warp.tsdf {name}, IPD-sized, integrate_views, band, stride 4",
                *bench_ours(ipd_depths, ipd_K, ipd_T, device, "band", 4, args.reps))
            row(f"sdt6d_warp.tsdf {name}, IPD-sized, integrate_views, surface, stride 1",
                *bench_ours(ipd_depths, ipd_K, ipd_T, device, "surface", 1, args.reps))


if __name__ == "__main__":
    main()
