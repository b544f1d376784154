"""Post-processing benchmark: DBSCAN on translation votes and batched ICP refinement.

DBSCAN: vote-like points (30 Gaussian clusters of sigma 2 mm around centres in a 0.4 m box, 10%
uniform noise), eps 4 mm, min_samples 10, 20k and 200k points; sdt6d_warp.cluster.dbscan against
scikit-learn's DBSCAN and Open3D's PointCloud.cluster_dbscan (agreement reported as the adjusted
Rand index on scikit-learn's core points).

ICP: 8, 64 and 256 instances of 2,000 visible scene points each (one partial view of a 4,096-point
model, 0.5 mm noise, start 5 degrees / 5 mm off), 30 iterations, point-to-point, correspondence
distance 1 cm, scene -> model matching. Anchors: a loop over Open3D's registration_icp with the
same set-up (source = the instance's scene points, target = the model, init = T^-1, relative
criteria 0 so it runs exactly 30 iterations), and a brute-force torch ICP (torch.cdist nearest
neighbours + batched SVD), written here, on the same device as ours. Point-to-plane is timed for
ours too.

    python benchmarks/bench_postprocess.py --device cpu
    python benchmarks/bench_postprocess.py --device cuda:0

Timing: warm-up run first (kernel compilation), then the median of --repeats runs, with device
synchronisation around each run on CUDA. Anchors that take longer than a few seconds are run
once. Open3D is optional: without it its rows say so.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch
import warp as wp

from sdt6d_warp import _arrays
from sdt6d_warp.cluster import dbscan
from sdt6d_warp.icp import batched_icp
from _common import device_name  # noqa: E402

try:
    import open3d as o3d
except Exception as exc:  # missing, or missing its shared libraries
    o3d = None
    OPEN3D_MISSING = f"open3d not available ({type(exc).__name__}: {exc}); its anchors are skipped"
else:
    OPEN3D_MISSING = ""


def timed(fn, device: str, repeats: int) -> float:
    """Median wall time of fn() in ms, after one warm-up call."""
    fn()
    runs = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        runs.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(runs)


def once(fn, device: str) -> float:
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return (time.perf_counter() - t0) * 1e3


def sync(device: str) -> None:
    if device.startswith("cuda"):
        wp.synchronize_device(device)
        torch.cuda.synchronize(torch.device(device))


# -- DBSCAN ---------------------------------------------------------------------------------
def vote_like(n: int, rng: np.random.Generator) -> np.ndarray:
    n_noise = n // 10
    centres = rng.uniform(0.0, 0.4, size=(30, 3))
    votes = centres[rng.integers(0, 30, size=n - n_noise)] + rng.normal(size=(n - n_noise, 3)) * 0.002
    points = np.concatenate([votes, rng.uniform(0.0, 0.4, size=(n_noise, 3))])
    return points[rng.permutation(n)].astype(np.float32)


def bench_dbscan(device: str, sizes: list[int], repeats: int, sklearn_max: int) -> None:
    from sklearn.cluster import DBSCAN
    from sklearn.metrics import adjusted_rand_score

    eps, min_samples = 0.004, 10
    print(f"\nDBSCAN, vote-like points, eps {eps * 1e3:g} mm, min_samples {min_samples}")
    print(f"{'points':>8} {'sdt6d_warp':>12} {'scikit-learn':>13} {'open3d':>10} {'clusters':>9} {'ARI(core)':>10}")
    rng = np.random.default_rng(0)
    for n in sizes:
        points = vote_like(n, rng)
        ours_in = torch.as_tensor(points, device=torch.device(device))
        ms_ours = timed(lambda: dbscan(ours_in, eps, min_samples), device, repeats)
        labels = dbscan(ours_in, eps, min_samples).cpu().numpy()
        ms_sk, ari = "skipped", ""
        if n <= sklearn_max:
            t0 = time.perf_counter()
            ref = DBSCAN(eps=eps, min_samples=min_samples).fit(points.astype(np.float64))
            ms_sk = f"{(time.perf_counter() - t0) * 1e3:.1f}"
            core = np.zeros(n, bool)
            core[ref.core_sample_indices_] = True
            ari = f"{adjusted_rand_score(ref.labels_[core], labels[core]):.4f}"
        ms_o3d = "n/a"
        if o3d is not None:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
            reps = 1 if n > 50_000 else repeats
            ms = [once(lambda: cloud.cluster_dbscan(eps, min_samples), "cpu") for _ in range(reps)]
            ms_o3d = f"{statistics.median(ms):.1f}"
        print(f"{n:>8} {ms_ours:>10.1f}ms {ms_sk:>11}ms {ms_o3d:>8}ms {labels.max() + 1:>9} {ari:>10}")


# -- ICP ------------------------------------------------------------------------------------
def box_model(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals on an 8 x 5 x 3 cm box with a 3 x 3 x 4 cm post on one corner."""
    def faces(count, size, centre, skip=None):
        half = np.asarray(size) / 2
        area = np.repeat([size[1] * size[2], size[0] * size[2], size[0] * size[1]], 2).astype(float)
        if skip is not None:
            area[skip] = 0
        face = rng.choice(6, size=count, p=area / area.sum())
        p = rng.uniform(-1, 1, size=(count, 3)) * half
        axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
        p[np.arange(count), axis] = sign * half[axis]
        nrm = np.zeros((count, 3))
        nrm[np.arange(count), axis] = sign
        return p + centre, nrm
    a, na = faces(int(n * 0.7), (0.08, 0.05, 0.03), (0.0, 0.0, 0.0))
    b, nb = faces(n - len(a), (0.03, 0.03, 0.04), (0.025, 0.01, 0.035), skip=4)
    return np.concatenate([a, b]).astype(np.float32), np.concatenate([na, nb]).astype(np.float32)


def random_rotation(rng: np.random.Generator, angle: float | None = None) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    theta = rng.uniform(0, math.pi) if angle is None else angle
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K


def icp_problem(B: int, rng: np.random.Generator, model: np.ndarray, normals: np.ndarray, per_instance: int = 2000):
    T_gt = np.tile(np.eye(4), (B, 1, 1))
    scene, batch = [], []
    for b in range(B):
        T_gt[b, :3, :3] = random_rotation(rng)
        T_gt[b, :3, 3] = rng.uniform(-0.2, 0.2, size=3) + [0.0, 0.0, 0.7]
        world = model @ T_gt[b, :3, :3].T + T_gt[b, :3, 3]
        seen = np.flatnonzero(np.sum((normals @ T_gt[b, :3, :3].T) * world, axis=1) < 0)
        pick = rng.choice(seen, size=per_instance, replace=len(seen) < per_instance)
        scene.append(world[pick] + rng.normal(size=(per_instance, 3)) * 0.0005)
        batch.append(np.full(per_instance, b))
    T0 = T_gt.copy()
    for b in range(B):
        T0[b, :3, :3] = T_gt[b, :3, :3] @ random_rotation(rng, math.radians(5))
        d = rng.normal(size=3)
        T0[b, :3, 3] += 0.005 * d / np.linalg.norm(d)
    return np.concatenate(scene).astype(np.float32), np.concatenate(batch).astype(np.int32), T_gt, T0


def torch_icp(scene: torch.Tensor, model: torch.Tensor, T0: torch.Tensor, iterations: int, max_distance: float,
              chunk: int) -> torch.Tensor:
    """Brute-force ICP anchor (scene -> model, point-to-point): torch.cdist nearest neighbours,
    batched Kabsch via torch.linalg.svd. scene (B, P, 3) world, model (M, 3), T0 (B, 4, 4)."""
    T = T0.clone()
    for _ in range(iterations):
        R, t = T[:, :3, :3], T[:, :3, 3]
        src = torch.einsum("bji,bpj->bpi", R, scene - t[:, None])  # model frame
        dist, idx = [], []
        for s in range(0, len(src), chunk):
            d = torch.cdist(src[s:s + chunk], model[None].expand(min(chunk, len(src) - s), -1, -1))
            m = d.min(dim=2)
            dist.append(m.values)
            idx.append(m.indices)
        dist, idx = torch.cat(dist), torch.cat(idx)
        w = (dist <= max_distance).to(scene.dtype)[..., None]
        dst = model[idx]
        n = w.sum(dim=1).clamp_min(1.0)
        ms, md = (w * src).sum(1) / n, (w * dst).sum(1) / n
        H = torch.einsum("bpi,bpj->bij", w * (src - ms[:, None]), dst - md[:, None])
        U, _, Vh = torch.linalg.svd(H)
        V = Vh.transpose(1, 2)
        D = torch.ones_like(ms)
        D[:, 2] = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)))
        Rd = V @ torch.diag_embed(D) @ U.transpose(1, 2)
        td = md - torch.einsum("bij,bj->bi", Rd, ms)
        Rn = R @ Rd.transpose(1, 2)  # T <- T Delta^-1
        T = T.clone()
        T[:, :3, :3] = Rn
        T[:, :3, 3] = t - torch.einsum("bij,bj->bi", Rn, td)
    return T


def pose_error(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    R = np.einsum("bji,bjk->bik", T[:, :3, :3], T_gt[:, :3, :3])
    chord = np.linalg.norm(R - np.eye(3), axis=(1, 2)) / (2 * math.sqrt(2))
    angle = np.degrees(2 * np.arcsin(np.clip(chord, 0, 1)))
    return float(np.median(angle)), float(np.median(np.linalg.norm(T[:, :3, 3] - T_gt[:, :3, 3], axis=1)))


def bench_icp(device: str, counts: list[int], repeats: int, torch_cpu_max: int) -> None:
    iterations, distance = 30, 0.01
    rng = np.random.default_rng(1)
    model, normals = box_model(4096, rng)
    tdev = torch.device(device)
    print(f"\nBatched ICP, 2,000 scene points per instance, 4,096-point model, {iterations} iterations, "
          f"correspondences within {distance * 1e2:g} cm (median rotation / translation error after)")
    print(f"{'instances':>9} {'sdt6d_warp p2p':>18} {'sdt6d_warp p2plane':>19} {'open3d loop':>14} {'torch brute':>14}")
    for B in counts:
        scene, batch, T_gt, T0 = icp_problem(B, rng, model, normals)
        args = [torch.as_tensor(a, device=tdev) for a in (scene, batch, model, np.zeros(len(model), np.int32), T0)]
        model_normals = torch.as_tensor(normals, device=tdev)
        cols = []
        for method in ("point_to_point", "point_to_plane"):
            run = lambda: batched_icp(*args, max_iterations=iterations, max_correspondence_distance=distance,  # noqa: E731
                                      method=method, tolerance=0.0, model_normals=model_normals,
                                      instance_model=torch.zeros(B, dtype=torch.int32, device=tdev))
            ms = timed(run, device, repeats)
            err = pose_error(run().transformation.cpu().numpy().astype(np.float64), T_gt)
            cols.append(f"{ms:.1f}ms {err[0]:.2f}d/{err[1] * 1e3:.2f}mm")
        if o3d is None:
            cols.append("n/a")
        else:
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.astype(np.float64)))
            sources = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene[batch == b].astype(np.float64)))
                       for b in range(B)]
            est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
            crit = o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0,
                                                                    max_iteration=iterations)
            out = []

            def loop():
                out.clear()
                for b in range(B):
                    r = o3d.pipelines.registration.registration_icp(sources[b], target, distance,
                                                                    np.linalg.inv(T0[b]), est, crit)
                    out.append(np.linalg.inv(r.transformation))
            ms = statistics.median([once(loop, "cpu") for _ in range(1 if B > 8 else repeats)])
            err = pose_error(np.stack(out), T_gt)
            cols.append(f"{ms:.1f}ms {err[0]:.2f}d/{err[1] * 1e3:.2f}mm")
        if device == "cpu" and B > torch_cpu_max:
            cols.append("skipped")
        else:
            s = torch.as_tensor(scene, device=tdev).view(B, -1, 3)
            m = torch.as_tensor(model, device=tdev)
            t0 = torch.as_tensor(T0, dtype=torch.float32, device=tdev)
            run = lambda: torch_icp(s, m, t0, iterations, distance, chunk=16)  # noqa: E731
            ms = timed(run, device, repeats) if device != "cpu" else once(run, device)
            err = pose_error(run().cpu().numpy().astype(np.float64), T_gt)
            cols.append(f"{ms:.1f}ms {err[0]:.2f}d/{err[1] * 1e3:.2f}mm")
        print(f"{B:>9} " + " ".join(f"{c:>18}" for c in cols))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N (ours and the torch anchor run there)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dbscan-sizes", type=int, nargs="*", default=[20_000, 200_000])
    parser.add_argument("--icp-instances", type=int, nargs="*", default=[8, 64, 256])
    parser.add_argument("--sklearn-max", type=int, default=200_000, help="largest size given to scikit-learn")
    parser.add_argument("--torch-cpu-max", type=int, default=8, help="largest instance count for the torch anchor on CPU")
    args = parser.parse_args()
    _arrays.init_warp()
    device = _arrays.normalize_device(args.device)
    if device == "cpu":
        print(f"device: {device_name(device)}, {torch.get_num_threads()} torch threads; Warp runs CPU kernels on one thread")
    else:
        print(f"device: {device_name(device)}")
    if OPEN3D_MISSING:
        print(f"note: {OPEN3D_MISSING}")
    else:
        print(f"open3d {o3d.__version__} anchors run on the CPU")
    if args.dbscan_sizes:
        bench_dbscan(device, args.dbscan_sizes, args.repeats, args.sklearn_max)
    if args.icp_instances:
        bench_icp(device, args.icp_instances, args.repeats, args.torch_cpu_max)


if __name__ == "__main__":
    main()
