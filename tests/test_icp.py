"""Batched ICP: exact recovery, convergence on partial views, agreement with Open3D's
registration_icp, degenerate instances."""
import math

import numpy as np
import pytest
import torch
from _references import reference

from sdt6d_warp.icp import batched_icp


def rotation_about(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def random_rotations(n, rng):
    return np.stack([rotation_about(rng.normal(size=3), rng.uniform(0, math.pi)) for _ in range(n)])


def box_surface(n, size, centre, rng, skip_face=None):
    """n points on the faces of an axis-aligned box, with outward normals."""
    half = np.asarray(size) / 2
    areas = np.array([size[1] * size[2], size[1] * size[2], size[0] * size[2], size[0] * size[2],
                      size[0] * size[1], size[0] * size[1]], np.float64)
    if skip_face is not None:
        areas[skip_face] = 0
    face = rng.choice(6, size=n, p=areas / areas.sum())
    p = rng.uniform(-1, 1, size=(n, 3)) * half
    axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
    p[np.arange(n), axis] = sign * half[axis]
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return p + centre, normals


def part(n, rng):
    """An asymmetric synthetic part: an 8 x 5 x 3 cm block with a 3 x 3 x 4 cm post on one corner."""
    na = int(n * 0.7)
    a, na_ = box_surface(na, (0.08, 0.05, 0.03), (0, 0, 0), rng)
    b, nb_ = box_surface(n - na, (0.03, 0.03, 0.04), (0.025, 0.01, 0.035), rng, skip_face=4)
    return np.concatenate([a, b]).astype(np.float32), np.concatenate([na_, nb_]).astype(np.float32)


def world_poses(n, rng):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = random_rotations(n, rng)
    T[:, :3, 3] = rng.uniform(-0.15, 0.15, size=(n, 3)) + [0, 0, 0.6]
    return T


def visible_scene(model, normals, T, rng, count=1200, noise=0.0):
    """Scene points of each instance as a camera at the world origin sees them: only the points
    whose normal faces the camera, subsampled, with optional Gaussian noise."""
    points, batch, point_normals = [], [], []
    for b, Tb in enumerate(T):
        w = model @ Tb[:3, :3].T + Tb[:3, 3]
        n = normals @ Tb[:3, :3].T
        seen = np.flatnonzero(np.sum(n * w, axis=1) < 0)
        pick = rng.choice(seen, size=min(count, len(seen)), replace=False)
        points.append(w[pick] + rng.normal(size=(len(pick), 3)) * noise)
        point_normals.append(n[pick])
        batch.append(np.full(len(pick), b))
    return (np.concatenate(points).astype(np.float32), np.concatenate(batch).astype(np.int32),
            np.concatenate(point_normals).astype(np.float32))


def perturb(T, angle, shift, rng):
    """Right-multiplied error: rotation of `angle` about a random model axis, then a world shift of
    length `shift` in a random direction."""
    out = T.copy()
    for b in range(len(T)):
        out[b, :3, :3] = T[b, :3, :3] @ rotation_about(rng.normal(size=3), angle)
        d = rng.normal(size=3)
        out[b, :3, 3] = T[b, :3, 3] + shift * d / np.linalg.norm(d)
    return out


def pose_errors(T, T_ref):
    R = np.einsum("bji,bjk->bik", T[:, :3, :3], T_ref[:, :3, :3])
    # |R - I|_F = 2 sqrt(2) sin(angle / 2): accurate for small angles, unlike arccos of the trace
    chord = np.linalg.norm(R - np.eye(3), axis=(1, 2)) / (2 * math.sqrt(2))
    angle = np.degrees(2 * np.arcsin(np.clip(chord, 0, 1)))
    return angle, np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1)


def to_torch(device, *arrays):
    tdev = torch.device("cpu" if device == "cpu" else "cuda:0")
    return [None if a is None else torch.as_tensor(a, device=tdev) for a in arrays]


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
@pytest.mark.parametrize("correspondence", ["scene_to_model", "model_to_scene"])
def test_exact_recovery_noise_free(device, method, correspondence):
    rng = np.random.default_rng(0)
    model, normals = part(3000, rng)
    T_gt = world_poses(3, rng)
    # every model point, exactly posed: both directions have exact correspondences
    scene = np.concatenate([model @ T[:3, :3].T + T[:3, 3] for T in T_gt]).astype(np.float32)
    batch = np.repeat(np.arange(3), len(model)).astype(np.int32)
    T0 = perturb(T_gt, math.radians(3), 0.003, rng)
    normals_kw = {"model_normals": normals} if correspondence == "scene_to_model" else {
        "scene_normals": np.concatenate([normals @ T[:3, :3].T for T in T_gt])}
    res = batched_icp(scene, batch, model, np.zeros(len(model), np.int32), T0, np.zeros(3, np.int32),
                      max_iterations=40, max_correspondence_distance=0.01, method=method, tolerance=0,
                      correspondence=correspondence, **(normals_kw if method == "point_to_plane" else {}))
    angle, shift = pose_errors(res.transformation, T_gt)
    assert angle.max() < 2e-3 and shift.max() < 2e-6
    np.testing.assert_allclose(res.fitness, 1.0)
    assert res.inlier_rmse.max() < 2e-6
    assert (res.iterations == 40).all()


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_converges_from_15_degrees_and_1_cm_on_partial_views(device, method):
    rng = np.random.default_rng(1)
    model, normals = part(4096, rng)
    T_gt = world_poses(6, rng)
    scene, batch, _ = visible_scene(model, normals, T_gt, rng, noise=0.0003)
    T0 = perturb(T_gt, math.radians(15), 0.01, rng)
    s, b, m, mb, t0 = to_torch(device, scene, batch, model, np.zeros(len(model), np.int32), T0)
    res = batched_icp(s, b, m, mb, t0, torch.zeros(6, dtype=torch.int32, device=s.device), max_iterations=60,
                      max_correspondence_distance=0.03, method=method)
    assert isinstance(res.transformation, torch.Tensor) and res.transformation.shape == (6, 4, 4)
    angle0, shift0 = pose_errors(T0, T_gt)
    angle, shift = pose_errors(res.transformation.cpu().numpy().astype(np.float64), T_gt)
    assert angle0.min() > 14.9 and shift0.min() > 0.009
    assert angle.max() < 0.5 and shift.max() < 0.0005, (angle, shift)
    assert (res.fitness.cpu().numpy() > 0.99).all()
    assert (res.inlier_rmse.cpu().numpy() < 0.0006).all()


def _open3d_icp(o3d, source, target, target_normals, init, method, distance, iterations):
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source.astype(np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.astype(np.float64)))
    if method == "point_to_plane":
        tgt.normals = o3d.utility.Vector3dVector(target_normals.astype(np.float64))
        est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    else:
        est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0,
                                                                 max_iteration=iterations)
    return o3d.pipelines.registration.registration_icp(src, tgt, distance, init, est, criteria)


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
@pytest.mark.parametrize("correspondence", ["model_to_scene", "scene_to_model"])
def test_agrees_with_open3d(device, method, correspondence):
    """model_to_scene is Open3D's own set-up (source = model, target = the instance's scene
    points, init = T); scene_to_model is Open3D with the roles swapped (source = scene points,
    target = model, init = T^-1, result inverted). Both run exactly the same number of
    iterations (relative criteria 0 in Open3D, tolerance 0 here) from the same start, with the
    same target normals.

    Tolerances: after 1 and 3 steps the poses agree to float32 rounding. Over 30 steps the
    float32 pose (about 1e-5 degrees from Open3D's float64 one) can resolve a near-tie (two
    scene points within ~1e-8 m of equally near, seen in this data) the other way; one swapped
    correspondence moves the point-to-plane fixed point by up to ~0.01 degrees, hence the
    looser final bound."""
    o3d = reference("open3d")
    rng = np.random.default_rng(2)
    model, model_normals = part(2500, rng)
    T_gt = world_poses(3, rng)
    scene, batch, scene_normals = visible_scene(model, model_normals, T_gt, rng, count=900, noise=0.0005)
    T0 = perturb(T_gt, math.radians(6), 0.004, rng)
    distance = 0.015
    inputs = to_torch(device, scene, batch, model, np.zeros(len(model), np.int32), T0)
    normals = dict(zip(("model_normals", "scene_normals", "instance_model"),
                       to_torch(device, model_normals, scene_normals, np.zeros(3, np.int32))))
    for iterations, max_angle, max_shift in ((1, 5e-4, 5e-7), (3, 5e-4, 5e-7), (30, 0.02, 2e-5)):
        res = batched_icp(*inputs, max_iterations=iterations, max_correspondence_distance=distance, method=method,
                          tolerance=0.0, correspondence=correspondence, **normals)
        T = res.transformation.cpu().numpy().astype(np.float64)
        for b in range(3):
            mine = batch == b
            if correspondence == "model_to_scene":
                ref = _open3d_icp(o3d, model, scene[mine], scene_normals[mine], T0[b], method, distance, iterations)
                T_ref = ref.transformation
            else:
                ref = _open3d_icp(o3d, scene[mine], model, model_normals, np.linalg.inv(T0[b]), method, distance,
                                  iterations)
                T_ref = np.linalg.inv(ref.transformation)
            angle, shift = pose_errors(T[b:b + 1], T_ref[None])
            assert angle[0] < max_angle and shift[0] < max_shift, (iterations, b, angle, shift)
            sources = len(model) if correspondence == "model_to_scene" else mine.sum()
            assert abs(float(res.fitness[b]) - ref.fitness) <= 2.0 / sources
            assert abs(float(res.inlier_rmse[b]) - ref.inlier_rmse) < 2e-6 + 1e-3 * ref.inlier_rmse
            assert int(res.iterations[b]) == iterations


def test_degenerate_instances_keep_their_pose(device):
    rng = np.random.default_rng(3)
    model, normals = part(2000, rng)
    T_gt = world_poses(5, rng)
    scene, batch, _ = visible_scene(model, normals, T_gt[:1], rng, count=800)
    far = (T_gt[1, :3, 3] + np.array([0.5, 0.0, 0.0]) + rng.normal(size=(50, 3)) * 0.01).astype(np.float32)
    # instance 2: a single correspondence; instance 3: two; instance 4: no points at all
    one = (model[:1] @ T_gt[2, :3, :3].T + T_gt[2, :3, 3]).astype(np.float32)
    two = (model[1:3] @ T_gt[3, :3, :3].T + T_gt[3, :3, 3]).astype(np.float32)
    scene = np.concatenate([scene, far, one, two])
    batch = np.concatenate([batch, np.full(50, 1), [2], [3, 3]]).astype(np.int32)
    for method in ("point_to_point", "point_to_plane"):
        res = batched_icp(*to_torch(device, scene, batch, model, np.zeros(len(model), np.int32), T_gt),
                          instance_model=to_torch(device, np.zeros(5, np.int32))[0], max_iterations=10,
                          max_correspondence_distance=0.01, method=method, tolerance=0.0)
        T = res.transformation.cpu().numpy()
        fit, rmse = res.fitness.cpu().numpy(), res.inlier_rmse.cpu().numpy()
        assert np.isfinite(T).all() and np.isfinite(fit).all() and np.isfinite(rmse).all()
        for b in (1, 4):
            np.testing.assert_allclose(T[b], T_gt[b], atol=1e-6)
            assert fit[b] == 0.0 and rmse[b] == 0.0
        np.testing.assert_allclose(fit[2:4], 1.0)
        angle, shift = pose_errors(T[:1].astype(np.float64), T_gt[:1])
        assert angle[0] < 0.05 and shift[0] < 5e-5


def test_flat_patch_point_to_plane_stays_finite(device):
    # a plane constrains only 3 of 6 degrees of freedom: the 6x6 system is singular
    rng = np.random.default_rng(4)
    model = np.c_[rng.uniform(-0.05, 0.05, size=(1000, 2)), np.zeros(1000)].astype(np.float32)
    T0 = np.eye(4)[None].copy()
    scene = (model[:500] + np.array([0, 0, 0.002])).astype(np.float32)
    res = batched_icp(*to_torch(device, scene, np.zeros(500, np.int32), model, np.zeros(1000, np.int32), T0),
                      max_iterations=5, max_correspondence_distance=0.01, method="point_to_plane", tolerance=0.0)
    T = res.transformation.cpu().numpy()
    assert np.isfinite(T).all()
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)  # no step is taken on a singular system


def test_tolerance_stops_converged_instances(device):
    rng = np.random.default_rng(5)
    model, _ = part(2000, rng)
    T_gt = world_poses(4, rng)
    scene = np.concatenate([model[:1500] @ T[:3, :3].T + T[:3, 3] for T in T_gt]).astype(np.float32)
    batch = np.repeat(np.arange(4), 1500).astype(np.int32)
    T0 = perturb(T_gt, math.radians(2), 0.002, rng)
    args = to_torch(device, scene, batch, model, np.zeros(len(model), np.int32), T0)
    im = to_torch(device, np.zeros(4, np.int32))[0]
    early = batched_icp(*args, instance_model=im, max_iterations=100, max_correspondence_distance=0.01, tolerance=1e-7,
                        check_every=3)
    its = early.iterations.cpu().numpy()
    assert (its < 100).all() and (its > 2).all()
    angle, shift = pose_errors(early.transformation.cpu().numpy().astype(np.float64), T_gt)
    assert angle.max() < 0.01 and shift.max() < 1e-5


def test_models_shared_across_instances(device):
    rng = np.random.default_rng(6)
    part_a, normals_a = part(1500, rng)
    part_b = (part_a * np.array([1.3, 0.8, 1.1])).astype(np.float32)  # a second, different model
    model = np.concatenate([part_a, part_b])
    model_batch = np.r_[np.zeros(1500), np.ones(1500)].astype(np.int32)
    instance_model = np.array([1, 0, 1, 1, 0])
    T_gt = world_poses(5, rng)
    scene = np.concatenate([model[model_batch == m] @ T[:3, :3].T + T[:3, 3] for m, T in zip(instance_model, T_gt)])
    batch = np.repeat(np.arange(5), 1500).astype(np.int32)
    order = rng.permutation(len(scene))  # scene points need not be grouped by instance
    T0 = perturb(T_gt, math.radians(4), 0.003, rng)
    res = batched_icp(scene[order].astype(np.float32), batch[order], model, model_batch, T0, instance_model,
                      max_iterations=30, max_correspondence_distance=0.01)
    assert isinstance(res.transformation, np.ndarray)
    angle, shift = pose_errors(res.transformation.astype(np.float64), T_gt)
    assert angle.max() < 0.01 and shift.max() < 1e-5


def test_per_instance_correspondence_distances_equal_separate_runs(device):
    """One distance per instance: each instance refines as it would alone with its own distance
    (an instance's result never depends on the others')."""
    rng = np.random.default_rng(8)
    model, _ = part(1500, rng)
    T_gt = world_poses(3, rng)
    scene = np.concatenate([model[:1200] @ T[:3, :3].T + T[:3, 3] for T in T_gt]).astype(np.float32)
    scene += rng.normal(0, 0.002, scene.shape).astype(np.float32)  # noise: the distance changes the inliers
    batch = np.repeat(np.arange(3), 1200).astype(np.int32)
    T0 = perturb(T_gt, math.radians(3), 0.004, rng)
    distances = np.array([0.002, 0.004, 0.03])
    mb = np.zeros(len(model), np.int32)
    im = to_torch(device, np.zeros(3, np.int32))[0]
    together = batched_icp(*to_torch(device, scene, batch, model, mb, T0), instance_model=im,
                           max_iterations=15, max_correspondence_distance=distances, tolerance=0.0)
    for b, d in enumerate(distances):
        own = batch == b
        alone = batched_icp(*to_torch(device, scene[own], np.zeros(own.sum(), np.int32), model, mb, T0[b:b + 1]),
                            max_iterations=15, max_correspondence_distance=float(d), tolerance=0.0)
        np.testing.assert_allclose(together.transformation.cpu().numpy()[b], alone.transformation.cpu().numpy()[0],
                                   atol=1e-6)
        assert float(together.fitness[b]) == pytest.approx(float(alone.fitness[0]), abs=1e-7)
    fits = together.fitness.cpu().numpy()
    assert fits[0] < fits[1] < fits[2]  # the distances were really used
    with pytest.raises(ValueError, match="one per instance"):
        batched_icp(*to_torch(device, scene, batch, model, mb, T0), instance_model=im,
                    max_correspondence_distance=distances[:2])


def test_bad_arguments():
    model = np.zeros((10, 3), np.float32)
    scene = np.zeros((4, 3), np.float32)
    T = np.eye(4)[None]
    with pytest.raises(ValueError, match="method"):
        batched_icp(scene, np.zeros(4, np.int32), model, np.zeros(10, np.int32), T, method="plane")
    with pytest.raises(ValueError, match="rigid"):
        batched_icp(scene, np.zeros(4, np.int32), model, np.zeros(10, np.int32), 2 * T)
    with pytest.raises(ValueError, match="scene_batch"):
        batched_icp(scene, np.array([0, 0, 1, 0], np.int32), model, np.zeros(10, np.int32), T)
    with pytest.raises(ValueError, match="instance_model"):
        batched_icp(scene, np.zeros(4, np.int32), model, np.zeros(10, np.int32), T, instance_model=np.array([2]))
    with pytest.raises(ValueError, match="max_correspondence_distance"):
        batched_icp(scene, np.zeros(4, np.int32), model, np.zeros(10, np.int32), T, max_correspondence_distance=0)
    with pytest.raises(ValueError, match="model_normals"):
        batched_icp(scene, np.zeros(4, np.int32), model, np.zeros(10, np.int32), T, method="point_to_plane",
                    model_normals=np.zeros((3, 3), np.float32))


def test_repeatable_and_close_to_cpu(device):
    """Block reductions, not float atomics: the same result run to run; CUDA agrees with the
    CPU up to float32 summation order."""
    rng = np.random.default_rng(8)
    model, normals = part(3000, rng)
    T_gt = world_poses(10, rng)
    scene, batch, _ = visible_scene(model, normals, T_gt, rng, count=1000, noise=0.0005)
    T0 = perturb(T_gt, math.radians(5), 0.005, rng)
    kw = dict(instance_model=np.zeros(10, np.int32), max_iterations=20, max_correspondence_distance=0.01,
              tolerance=0.0)
    args = to_torch(device, scene, batch, model, np.zeros(len(model), np.int32), T0)
    kw_dev = dict(kw, instance_model=to_torch(device, kw["instance_model"])[0])
    for method in ("point_to_point", "point_to_plane"):
        first = batched_icp(*args, method=method, model_normals=to_torch(device, normals)[0], **kw_dev)
        again = batched_icp(*args, method=method, model_normals=to_torch(device, normals)[0], **kw_dev)
        assert torch.equal(first.transformation, again.transformation)
        assert torch.equal(first.fitness, again.fitness)
        if device != "cpu":
            cpu = batched_icp(scene, batch, model, np.zeros(len(model), np.int32), T0, method=method,
                              model_normals=normals, **kw)
            angle, shift = pose_errors(first.transformation.cpu().numpy().astype(np.float64),
                                       cpu.transformation.astype(np.float64))
            assert angle.max() < 0.01 and shift.max() < 1e-5
