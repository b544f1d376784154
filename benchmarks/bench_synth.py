"""Synthetic scene generation speed: scenes per second (pile + render of all views + sensor model
+ visibility counts + host copy of the sample), with a per-stage breakdown, and the ray-cast
render against Open3D's RaycastingScene on the same mesh and rays (the anchor; skipped with a
note when open3d is missing).

  python benchmarks/bench_synth.py --device cuda --cameras 5 --width 1280 --height 1024 --objects 30
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import warp as wp

from sdt6d_warp._arrays import init_warp, normalize_device
from sdt6d_warp.data.render import raycast_views
from sdt6d_warp.data.synth import MAX_RAY, CameraRig, SceneGenerator
from _common import device_name  # noqa: E402


def timed(fn, device, repeats):
    out, times = None, []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        out = fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--objects", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    init_warp()
    device = normalize_device(args.device)
    name = device_name(device)
    print(f"device: {device} ({name}); {args.cameras} cameras {args.width}x{args.height}, {args.objects} parts")

    gen = SceneGenerator(rig=CameraRig(num_cameras=args.cameras, image_sizes=((args.width, args.height),)),
                         num_objects=args.objects, device=device)
    gen.generate(0, 0)  # warm-up: kernel compilation / load
    counter = iter(range(1, 10**6))
    _, t_scene = timed(lambda: gen.generate(0, next(counter)), device, args.repeats)

    rng = np.random.default_rng(1)
    _, t_pile = timed(lambda: gen.piles.build(args.objects, rng), device, args.repeats)
    pile = gen.piles.build(args.objects, np.random.default_rng(2))
    (scene, R, t), t_mesh = timed(lambda: gen._scene_mesh(pile), device, args.repeats)
    Ks, Ts, sizes = gen.rig.sample(np.random.default_rng(3))
    views, t_render = timed(lambda: raycast_views(scene, Ks, Ts, sizes, MAX_RAY), device, args.repeats)
    measured, t_sensor = timed(lambda: gen.sensor.apply(scene, views, Ks, Ts, seed=1), device, args.repeats)
    _, t_vis = timed(lambda: gen._visibility(views, measured, Ks, Ts, sizes, pile, R, t), device, args.repeats)

    pixels = sum(w * h for w, h in sizes)
    print(f"sdt6d-warp full scene (pile+mesh+render+sensor+visibility+host copy): {t_scene * 1e3:9.1f} ms "
          f"= {1.0 / t_scene:.2f} scenes/s")
    print(f"  pile ({args.objects} drops, {gen.piles.candidates} candidates each): {t_pile * 1e3:9.1f} ms")
    print(f"  scene mesh assembly + BVH ({scene.num_faces} faces):        {t_mesh * 1e3:9.1f} ms")
    print(f"  ray-cast render, {pixels / 1e6:.2f} Mpx in one launch:          {t_render * 1e3:9.1f} ms")
    print(f"  sensor model (noise, dropout, projector shadows):      {t_sensor * 1e3:9.1f} ms")
    print(f"  visibility counts (BOP px_count_all/visib, boxes):     {t_vis * 1e3:9.1f} ms")

    try:
        import open3d as o3d
    except Exception as e:  # noqa: BLE001 - any import failure means no anchor
        print(f"anchor open3d RaycastingScene: skipped ({type(e).__name__}: open3d not available)")
        return
    V = scene.points.numpy()
    F = scene.indices.numpy().reshape(-1, 3)
    o3d_scene = o3d.t.geometry.RaycastingScene()
    o3d_scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    rays = []
    for K, T, (w, h) in zip(Ks, Ts, sizes):
        v, u = np.mgrid[:h, :w]
        d = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ T[:3, :3]
        o = np.broadcast_to(-T[:3, :3].T @ T[:3, 3], d.shape)
        rays.append(np.concatenate([o, d / np.linalg.norm(d, axis=1, keepdims=True)], 1))
    rays = o3d.core.Tensor(np.concatenate(rays).astype(np.float32))
    o3d_scene.cast_rays(rays)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ans = o3d_scene.cast_rays(rays)
        times.append(time.perf_counter() - t0)
    t_o3d = statistics.median(times)
    hit = np.isfinite(ans["t_hit"].numpy())
    ours = views.depth.numpy() > 0
    print(f"anchor open3d RaycastingScene.cast_rays (CPU, same rays):  {t_o3d * 1e3:9.1f} ms "
          f"(hit masks agree on {np.mean(hit == ours) * 100:.3f} % of pixels)")


if __name__ == "__main__":
    main()
