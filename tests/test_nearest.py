"""Grouped nearest-neighbour index and the batched nearest-surface query, against brute force."""
import math

import numpy as np
import pytest
import torch
import warp as wp

from sdt6d_warp.nearest import PointGridIndex, nearest_surface


def _rotations(n, rng):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def _sphere_shell(n, radius, rng):
    p = rng.normal(size=(n, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True) * radius).astype(np.float32)


def _brute_grouped(queries, q_group, points, p_group, max_distance):
    d = torch.cdist(torch.as_tensor(queries, dtype=torch.float64), torch.as_tensor(points, dtype=torch.float64))
    d[torch.as_tensor(q_group)[:, None] != torch.as_tensor(p_group)[None, :]] = math.inf
    dist, index = d.min(dim=1)
    dist, index = dist.numpy().copy(), index.numpy().copy()
    far = ~(dist <= max_distance)
    index[far] = -1
    dist[far] = math.inf
    # the second-best distance, to skip near-ties that float32 cannot order
    two = torch.sort(d, dim=1).values[:, :2].numpy()
    with np.errstate(invalid="ignore"):
        gap = np.nan_to_num(two[:, 1] - two[:, 0], nan=math.inf)
    return index, dist, gap


@pytest.mark.parametrize("cells_per_point", [0.02, 1.0, 20.0])
@pytest.mark.parametrize("max_distance", [0.004, 0.03, math.inf])
def test_grouped_query_matches_brute_force(device, cells_per_point, max_distance):
    rng = np.random.default_rng(3)
    points = np.concatenate([_sphere_shell(700, 0.04, rng), rng.uniform(-0.05, 0.05, size=(300, 3)).astype(np.float32)])
    groups = rng.integers(0, 3, size=len(points)).astype(np.int32)  # group 3 stays empty
    near = points[rng.integers(0, len(points), 1000)] + rng.normal(size=(1000, 3)) * 0.003
    queries = np.concatenate([near, rng.uniform(-0.12, 0.12, size=(500, 3))]).astype(np.float32)
    q_group = rng.integers(0, 4, size=len(queries)).astype(np.int32)
    index = PointGridIndex(wp.array(points, dtype=wp.vec3, device=device), wp.array(groups, device=device), 4,
                           cells_per_point=cells_per_point)
    got_index, got_dist = index.query(wp.array(queries, dtype=wp.vec3, device=device),
                                      wp.array(q_group, device=device), max_distance)
    got_index, got_dist = got_index.numpy(), got_dist.numpy()
    ref_index, ref_dist, gap = _brute_grouped(queries, q_group, points, groups, max_distance)
    assert np.array_equal(np.isinf(got_dist), np.isinf(ref_dist))
    found = np.isfinite(ref_dist)
    assert found.sum() > 100 and (~found).sum() > 100  # both outcomes are exercised
    np.testing.assert_allclose(got_dist[found], ref_dist[found], atol=2e-7)
    clear = found & (gap > 1e-6)
    assert np.array_equal(got_index[clear], ref_index[clear])
    assert np.array_equal(got_index[~found], np.full((~found).sum(), -1))


def test_query_radius_is_inclusive_and_ties_take_the_smaller_index(device):
    # dyadic coordinates: every distance below is exact in float32
    points = np.array([[0.5, 0, 0], [-0.5, 0, 0], [0, 0.75, 0], [0.5, 0, 0]], dtype=np.float32)
    index = PointGridIndex(wp.array(points, dtype=wp.vec3, device=device), wp.zeros(4, dtype=wp.int32, device=device), 1)
    queries = wp.array(np.zeros((1, 3), np.float32), dtype=wp.vec3, device=device)
    group = wp.zeros(1, dtype=wp.int32, device=device)
    i, d = index.query(queries, group, 0.5)
    assert i.numpy()[0] == 0 and d.numpy()[0] == 0.5  # points 0, 1 and 3 tie at exactly 0.5
    i, d = index.query(queries, group, 0.4999)
    assert i.numpy()[0] == -1 and np.isinf(d.numpy()[0])


def test_empty_index_and_far_queries(device):
    index = PointGridIndex(wp.zeros(0, dtype=wp.vec3, device=device), wp.zeros(0, dtype=wp.int32, device=device), 2)
    i, d = index.query(wp.array(np.ones((5, 3), np.float32), dtype=wp.vec3, device=device),
                       wp.zeros(5, dtype=wp.int32, device=device))
    assert (i.numpy() == -1).all() and np.isinf(d.numpy()).all()
    one = PointGridIndex(wp.array(np.zeros((1, 3), np.float32), dtype=wp.vec3, device=device),
                         wp.zeros(1, dtype=wp.int32, device=device), 1)
    i, d = one.query(wp.array(np.array([[1e6, -1e6, 3.0]], np.float32), dtype=wp.vec3, device=device),
                     wp.zeros(1, dtype=wp.int32, device=device))
    assert i.numpy()[0] == 0 and np.isclose(d.numpy()[0], math.sqrt(2e12 + 9), rtol=1e-6)


def test_index_rejects_bad_input(device):
    pts = wp.array(np.zeros((3, 3), np.float32), dtype=wp.vec3, device=device)
    with pytest.raises(ValueError, match="groups"):
        PointGridIndex(pts, wp.array(np.array([0, 1, 5], np.int32), device=device), 2)
    bad = np.zeros((3, 3), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        PointGridIndex(wp.array(bad, dtype=wp.vec3, device=device), wp.zeros(3, dtype=wp.int32, device=device), 1)
    index = PointGridIndex(pts, wp.zeros(3, dtype=wp.int32, device=device), 1)
    with pytest.raises(ValueError, match="query_group"):
        index.query(pts, wp.array(np.array([0, 0, 1], np.int32), device=device))


def test_normals_of_plane_and_sphere(device):
    rng = np.random.default_rng(5)
    plane = np.c_[rng.uniform(-0.05, 0.05, size=(800, 2)), np.zeros(800)].astype(np.float32)
    sphere = _sphere_shell(3000, 0.05, rng)
    points = np.concatenate([plane, sphere])
    groups = np.r_[np.zeros(800), np.ones(3000)].astype(np.int32)
    index = PointGridIndex(wp.array(points, dtype=wp.vec3, device=device), wp.array(groups, device=device), 2)
    n = index.estimate_normals().numpy()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.abs(n[:800, 2]).min() > 0.999
    radial = sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    assert np.median(np.abs(np.sum(n[800:] * radial, axis=1))) > 0.995


def _posed_scene(rng):
    models = [_sphere_shell(400, 0.03, rng), rng.uniform(-0.02, 0.02, size=(300, 3)).astype(np.float32),
              np.c_[rng.uniform(-0.04, 0.04, size=(200, 2)), np.zeros(200)].astype(np.float32)]
    model_points = np.concatenate(models)
    model_batch = np.concatenate([np.full(len(m), k) for k, m in enumerate(models)]).astype(np.int32)
    B = 7
    poses = np.tile(np.eye(4), (B, 1, 1))
    poses[:, :3, :3] = _rotations(B, rng)
    poses[:, :3, 3] = rng.uniform(-0.08, 0.08, size=(B, 3))
    instance_model = np.array([0, 1, 2, 0, 1, 0, 2])  # models shared by several instances
    instance_sample = np.array([0, 1, 0, 1, 1, 0, 1])
    return model_points, model_batch, poses, instance_model, instance_sample


def _brute_surface(queries, query_batch, model_points, model_batch, poses, instance_model, instance_sample, max_distance):
    """Every instance's model moved into the world, one dense distance matrix."""
    world, owner, index = [], [], []
    for b in range(len(poses)):
        sel = np.flatnonzero(model_batch == instance_model[b])
        world.append(model_points[sel].astype(np.float64) @ poses[b, :3, :3].T + poses[b, :3, 3])
        owner.append(np.full(len(sel), b))
        index.append(sel)
    world, owner, index = np.concatenate(world), np.concatenate(owner), np.concatenate(index)
    d = torch.cdist(torch.as_tensor(queries, dtype=torch.float64), torch.as_tensor(world)).numpy()
    d[query_batch[:, None] != instance_sample[owner][None, :]] = math.inf
    k = d.argmin(axis=1)
    two = np.sort(d, axis=1)[:, :2]
    best = two[:, 0].copy()
    best_i, best_b = index[k], owner[k]
    far = ~(best <= max_distance)
    best_i[far], best_b[far], best[far] = -1, -1, math.inf
    with np.errstate(invalid="ignore"):
        gap = np.nan_to_num(two[:, 1] - two[:, 0], nan=math.inf)
    return best_i, best_b, best, gap


@pytest.mark.parametrize("max_distance", [0.005, 0.02, math.inf])
def test_nearest_surface_matches_brute_force(device, max_distance):
    rng = np.random.default_rng(11)
    model_points, model_batch, poses, instance_model, instance_sample = _posed_scene(rng)
    # near the posed surfaces (voxels of the objects) and anywhere in the scene
    owner = rng.integers(0, len(poses), 2000)
    pick = np.array([rng.choice(np.flatnonzero(model_batch == instance_model[b])) for b in owner])
    surface = np.einsum("nij,nj->ni", poses[owner, :3, :3], model_points[pick]) + poses[owner, :3, 3]
    queries = np.concatenate([surface + rng.normal(size=surface.shape) * 0.004,
                              rng.uniform(-0.11, 0.11, size=(1000, 3))]).astype(np.float32)
    query_batch = rng.integers(0, 2, size=len(queries)).astype(np.int32)
    tdev = torch.device("cpu" if device == "cpu" else "cuda:0")
    got = nearest_surface(torch.as_tensor(queries, device=tdev), torch.as_tensor(model_points, device=tdev),
                          torch.as_tensor(model_batch, device=tdev), torch.as_tensor(poses, device=tdev),
                          torch.as_tensor(instance_model, device=tdev), torch.as_tensor(query_batch, device=tdev),
                          torch.as_tensor(instance_sample, device=tdev), max_distance)
    assert all(isinstance(t, torch.Tensor) and t.device.type == tdev.type for t in got)
    point_index, instance, distance = (t.cpu().numpy() for t in got)
    ref_i, ref_b, ref_d, gap = _brute_surface(queries, query_batch, model_points, model_batch, poses,
                                              instance_model, instance_sample, max_distance)
    found = np.isfinite(ref_d)
    assert found.sum() > 200
    assert np.array_equal(np.isfinite(distance), found)
    np.testing.assert_allclose(distance[found], ref_d[found], atol=1e-6)
    clear = found & (gap > 1e-5)
    assert np.array_equal(point_index[clear], ref_i[clear]) and np.array_equal(instance[clear], ref_b[clear])
    assert (point_index[~found] == -1).all() and (instance[~found] == -1).all()
    # the reported point really lies at the reported distance from the query
    hit = np.flatnonzero(found)
    world = np.einsum("nij,nj->ni", poses[instance[hit], :3, :3], model_points[point_index[hit]]) + poses[instance[hit], :3, 3]
    np.testing.assert_allclose(np.linalg.norm(world - queries[hit], axis=1), distance[hit], atol=1e-6)


def test_nearest_surface_defaults_ties_and_samples(device):
    rng = np.random.default_rng(2)
    model = _sphere_shell(300, 0.02, rng)
    T = np.tile(np.eye(4), (2, 1, 1))  # two identical instances of one model: every query ties
    queries = rng.uniform(-0.03, 0.03, size=(400, 3)).astype(np.float32)
    pi, inst, dist = nearest_surface(queries, model, np.zeros(300, np.int32), T, instance_model=np.zeros(2, np.int32),
                                     max_distance=0.01)
    assert isinstance(pi, np.ndarray)
    hit = pi >= 0
    assert hit.sum() > 50 and (inst[hit] == 0).all()
    # with samples, a query of sample 1 sees only instance 1
    pi, inst, dist = nearest_surface(queries, model, np.zeros(300, np.int32), T, instance_model=np.zeros(2, np.int32),
                                     query_batch=np.ones(400, np.int32), instance_sample=np.array([0, 1]), max_distance=0.01)
    assert (inst[pi >= 0] == 1).all() and (pi >= 0).sum() == hit.sum()
    # a sample without instances matches nothing
    pi, inst, dist = nearest_surface(queries, model, np.zeros(300, np.int32), T, instance_model=np.zeros(2, np.int32),
                                     query_batch=np.full(400, 2, np.int32), instance_sample=np.array([0, 1]))
    assert (pi == -1).all() and (inst == -1).all() and np.isinf(dist).all()


def test_nearest_surface_rejects_bad_input():
    model = np.zeros((4, 3), np.float32)
    mb = np.zeros(4, np.int32)
    q = np.zeros((2, 3), np.float32)
    scaled = np.eye(4)[None] * 2.0
    scaled[0, 3, 3] = 1.0
    with pytest.raises(ValueError, match="rigid"):
        nearest_surface(q, model, mb, scaled)
    with pytest.raises(ValueError, match="instance_model"):
        nearest_surface(q, model, mb, np.eye(4)[None], instance_model=np.array([3]))
    with pytest.raises(ValueError, match="together"):
        nearest_surface(q, model, mb, np.eye(4)[None], query_batch=np.zeros(2, np.int32))
    with pytest.raises(ValueError, match="max_distance"):
        nearest_surface(q, model, mb, np.eye(4)[None], max_distance=-1.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_queries_raise(device, bad):
    # a NaN query used to come back as 'no surface' (-1, inf), which a finite query far from
    # every surface also gets; it is an input error, as a non-finite model point is
    model = _sphere_shell(50, 0.02, np.random.default_rng(3))
    queries = np.zeros((3, 3), np.float32)
    queries[1, 2] = bad
    tdev = "cpu" if device == "cpu" else "cuda:0"
    with pytest.raises(ValueError, match="query_points: 1 points with non-finite coordinates"):
        nearest_surface(torch.as_tensor(queries, device=tdev), torch.as_tensor(model, device=tdev),
                        torch.zeros(50, dtype=torch.int32, device=tdev), torch.eye(4, device=tdev)[None],
                        max_distance=0.05)
    index = PointGridIndex(wp.array(model, dtype=wp.vec3, device=device), wp.zeros(50, dtype=wp.int32, device=device), 1)
    with pytest.raises(ValueError, match="queries: 1 points with non-finite coordinates"):
        index.query(wp.array(queries, dtype=wp.vec3, device=device), wp.zeros(3, dtype=wp.int32, device=device))
    # the finite rows alone are answered: the origin is 0.02 from every shell point
    _, _, dist = nearest_surface(queries[[0, 2]], model, np.zeros(50, np.int32), np.eye(4)[None])
    np.testing.assert_allclose(dist, [0.02, 0.02], rtol=1e-5)


def test_nearest_surface_same_on_cpu_and_cuda(cuda_device):
    rng = np.random.default_rng(12)
    model_points, model_batch, poses, instance_model, instance_sample = _posed_scene(rng)
    queries = rng.uniform(-0.1, 0.1, size=(5000, 3)).astype(np.float32)
    query_batch = rng.integers(0, 2, size=len(queries)).astype(np.int32)
    args = (model_points, model_batch, poses, instance_model, query_batch, instance_sample, 0.03)
    cpu = nearest_surface(queries, *args[:4], query_batch=args[4], instance_sample=args[5], max_distance=args[6])
    t = [torch.as_tensor(a, device=cuda_device) for a in (queries, *args[:6])]
    gpu = nearest_surface(t[0], t[1], t[2], t[3], t[4], t[5], t[6], 0.03)
    ref_i, ref_b, ref_d, gap = _brute_surface(queries, query_batch, model_points, model_batch, poses,
                                              instance_model, instance_sample, 0.03)
    # ties closer than float32 rounding may resolve differently (CUDA contracts multiply-adds)
    clear = gap > 1e-5
    for g, c in zip(gpu[:2], cpu[:2]):
        assert np.array_equal(g.cpu().numpy()[clear], c[clear])
    np.testing.assert_allclose(gpu[2].cpu().numpy(), cpu[2], atol=1e-6)
