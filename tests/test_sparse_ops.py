"""voxelize, coarsen, lift and window_partition against dense numpy references built from
np.floor and per-group Python dicts, on every device."""
from collections import defaultdict

import numpy as np
import pytest
import torch

from sdt6d_warp.sparse import SparseTensor, coarsen, lift, voxelize, window_partition
from sdt6d_warp.sparse.ops import lift_features, voxel_centers


def scene(rng, n, batch_count=2, centre=(-0.31, 0.12, -1.07), spread=0.06):
    """Points around a centre with negative coordinates, heavy voxel sharing, `batch_count` samples."""
    points = rng.normal(size=(n, 3)) * spread + np.array(centre)
    batch = rng.integers(0, batch_count, size=n)
    return points, batch


def group_rows(keys):
    """dict key -> list of row indices, rows in ascending order."""
    groups = defaultdict(list)
    for row, key in enumerate(map(tuple, keys)):
        groups[key].append(row)
    return groups


def reduce_rows(values, rows, reduce):
    v = values[rows]
    return {"mean": v.mean(0), "max": v.max(0), "first": v[0]}[reduce]


def to_np(t):
    return t.detach().cpu().numpy()


# ----------------------------------------------------------------------------------------------
# voxelize
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("reduce", ["mean", "max", "first"])
def test_voxelize_matches_a_dict_reference(device, reduce):
    rng = np.random.default_rng(1)
    points, batch = scene(rng, 3000)
    features = rng.normal(size=(3000, 3))
    vs = 0.01
    t, p2v, origin = voxelize(torch.tensor(points, device=device), torch.tensor(features, device=device), vs,
                              batch=torch.tensor(batch, device=device), reduce=reduce)

    want_origin = np.stack([np.floor(points[batch == b].min(0) / vs) * vs for b in range(2)])
    np.testing.assert_array_equal(to_np(origin), want_origin)
    sites = np.floor((points - want_origin[batch]) / vs).astype(np.int64)
    keys = np.concatenate([batch[:, None], sites], 1)
    groups = group_rows(keys)
    want_coords = np.array(sorted(groups), dtype=np.int64)  # lexicographic (batch, x, y, z)

    coords = to_np(t.indices)
    assert t.indices.dtype == torch.int32 and t.indices.device.type == torch.device(device).type
    np.testing.assert_array_equal(coords, want_coords)
    np.testing.assert_array_equal(coords[to_np(p2v)], keys)
    assert p2v.dtype == torch.int64
    for b in range(2):  # the default origin puts each sample's lowest site at 0
        np.testing.assert_array_equal(coords[coords[:, 0] == b, 1:].min(0), [0, 0, 0])
    assert t.spatial_shape == (want_coords[:, 1:].max(0) + 1).tolist()
    assert t.batch_size == 2 and t.voxel_size == vs
    np.testing.assert_array_equal(to_np(t.origin), want_origin)

    want_features = np.stack([reduce_rows(features, groups[tuple(c)], reduce) for c in want_coords])
    np.testing.assert_allclose(to_np(t.features), want_features, rtol=0, atol=1e-12)


def test_voxelize_centroid_offset_for_the_sdf_input(device):
    rng = np.random.default_rng(2)
    points, batch = scene(rng, 2000)
    phi = rng.uniform(-1, 1, size=(2000, 1)).astype(np.float32)
    vs = 0.008
    t, p2v, origin = voxelize(torch.tensor(points, dtype=torch.float32, device=device),
                              torch.tensor(phi, device=device), vs, batch=torch.tensor(batch, device=device),
                              centroid_offset=True)
    assert t.features.shape[1] == 4 and t.features.dtype == torch.float32
    p64 = points.astype(np.float32).astype(np.float64)
    o = to_np(origin)
    groups = group_rows(np.concatenate([batch[:, None], np.floor((p64 - o[batch]) / vs).astype(np.int64)], 1))
    coords = to_np(t.indices)
    assert len(groups) == len(coords)
    feats = to_np(t.features)
    for i, c in enumerate(coords):
        rows = groups[tuple(c)]
        centre = o[c[0]] + (c[1:] + 0.5) * vs
        np.testing.assert_allclose(feats[i, 0], phi[rows, 0].mean(), atol=1e-6)
        np.testing.assert_allclose(feats[i, 1:], (p64[rows].mean(0) - centre) / vs, atol=1e-5)
    assert np.all(feats[:, 1:] >= -0.5 - 1e-6) and np.all(feats[:, 1:] < 0.5 + 1e-6)


def test_voxel_centers_lie_in_their_points_voxels(device):
    rng = np.random.default_rng(14)
    points, batch = scene(rng, 1000)
    vs = 0.01
    t, p2v, origin = voxelize(torch.tensor(points, device=device), None, vs, batch=torch.tensor(batch, device=device))
    centres = to_np(voxel_centers(t))
    want = to_np(origin)[batch] + (np.floor((points - to_np(origin)[batch]) / vs) + 0.5) * vs
    np.testing.assert_allclose(centres[to_np(p2v)], want, rtol=0, atol=1e-12)
    assert np.all(np.abs(centres[to_np(p2v)] - points) <= vs / 2 + 1e-12)
    coarse, f2c = coarsen(t, 4)  # the coarse grid shares the origin: its centres are 4x apart
    np.testing.assert_allclose(to_np(voxel_centers(coarse))[to_np(f2c)] - centres,
                               np.zeros_like(centres), atol=1.5 * vs + 1e-12)  # (4 - 1) / 2 fine voxels
    with pytest.raises(ValueError, match="metric frame"):
        voxel_centers(SparseTensor(t.features, t.indices, t.spatial_shape, 2))


def test_negative_coordinates_use_floor_not_truncation(device):
    # truncating -0.75 / 0.5 = -1.5 toward zero would give origin -0.5, above the lowest point
    points = torch.tensor([[-0.75, 0.0, 0.25], [0.0, -0.75, 0.0], [0.25, -0.3, -0.75]], dtype=torch.float64,
                          device=device)
    t, p2v, origin = voxelize(points, None, 0.5)
    np.testing.assert_array_equal(to_np(origin), [-1.0, -1.0, -1.0])
    coords = to_np(t.indices)[to_np(p2v)]
    np.testing.assert_array_equal(coords[:, 1:], [[0, 2, 2], [2, 0, 2], [2, 1, 0]])
    np.testing.assert_array_equal(to_np(t.features), np.ones((3, 1)))  # occupancy without features

    t2, p2v2, _ = voxelize(points, None, 0.5, origin=torch.tensor([-2.0, -2.0, -2.0]))
    np.testing.assert_array_equal(to_np(t2.indices)[to_np(p2v2)][:, 1:], [[2, 4, 4], [4, 2, 4], [4, 3, 2]])

    # integer sites shifted below zero: windows of (x - 3) // 2 with floor, not truncation
    sites = torch.tensor([[0, x, 0, 0] for x in range(6)], dtype=torch.int32, device=device)
    x = SparseTensor(torch.zeros((6, 1), device=device), sites, [6, 1, 1], 1)
    w = window_partition(x, 2, shift=(-3, 0, 0))
    np.testing.assert_array_equal(to_np(w.window_coords)[to_np(w.window_id), 1], [-2, -1, -1, 0, 0, 1])


def test_points_on_voxel_boundaries_go_to_the_upper_voxel(device):
    vs = 0.25  # exactly representable, so the boundaries are exact
    xs = np.array([-0.5, -0.25, 0.0, 0.25, 0.4999, 0.5])
    points = np.stack([xs, xs, -xs], 1)
    t, p2v, origin = voxelize(torch.tensor(points, device=device), None, vs)
    np.testing.assert_array_equal(to_np(origin), [-0.5, -0.5, -0.5])
    coords = to_np(t.indices)[to_np(p2v)]
    np.testing.assert_array_equal(coords[:, 1], [0, 1, 2, 3, 3, 4])
    np.testing.assert_array_equal(coords[:, 3], [4, 3, 2, 1, 0, 0])


def test_default_origin_never_lies_above_the_lowest_point(device):
    # floor(m / s) * s rounds above m for this m (m / s is exactly -1922.0): a naive origin would
    # put the lowest point at site -1
    m = -3.8440000000000003
    vs = 0.002
    assert np.floor(m / vs) * vs > m
    points = torch.tensor([[m, 0.0, 0.0], [0.0, m, 0.01]], dtype=torch.float64, device=device)
    t, p2v, origin = voxelize(points, None, vs)
    o = to_np(origin)
    assert o[0] <= m and o[1] <= m and o[0] == pytest.approx(np.floor(m / vs) * vs - vs)
    want = np.floor((to_np(points) - o) / vs).astype(np.int64)
    assert want.min() >= 0
    np.testing.assert_array_equal(to_np(t.indices)[to_np(p2v), 1:], want)


def test_batches_never_share_a_voxel(device):
    rng = np.random.default_rng(3)
    base = rng.normal(size=(200, 3)) * 0.02
    points = np.concatenate([base, base])
    batch = np.repeat([0, 1], 200)
    t, p2v, origin = voxelize(torch.tensor(points, device=device), None, 0.01, batch=torch.tensor(batch, device=device))
    p2v = to_np(p2v)
    coords = to_np(t.indices)
    assert set(p2v[:200]).isdisjoint(p2v[200:])
    np.testing.assert_array_equal(coords[p2v[:200], 0], 0)
    np.testing.assert_array_equal(coords[p2v[200:], 0], 1)
    np.testing.assert_array_equal(coords[p2v[:200], 1:], coords[p2v[200:], 1:])  # same cloud, same sites
    np.testing.assert_array_equal(to_np(origin)[0], to_np(origin)[1])


def test_empty_and_single_point(device):
    t, p2v, origin = voxelize(torch.zeros((0, 3), device=device), torch.zeros((0, 2), device=device), 0.1)
    assert len(t) == 0 and t.features.shape == (0, 2) and p2v.shape == (0,) and origin.shape == (3,)
    assert t.spatial_shape == [1, 1, 1]
    c, f2c = coarsen(t, 2)
    assert len(c) == 0 and f2c.shape == (0,)
    w = window_partition(t, 4)
    assert w.num_windows == 0 and w.offsets.tolist() == [0] and w.padded_index().shape == (0, 0)
    sel, par = lift(t, c, torch.zeros(0, dtype=torch.bool, device=device))
    assert sel.shape == (0,) and par.shape == (0,)

    t, p2v, origin = voxelize(torch.tensor([[-1.234, 5.678, -0.001]], device=device),
                              torch.tensor([[7.0]], device=device), 0.1, batch=torch.tensor([1], device=device))
    assert t.batch_size == 2 and t.indices.tolist() == [[1, 0, 0, 0]] and p2v.tolist() == [0]
    assert t.spatial_shape == [1, 1, 1] and t.features.tolist() == [[7.0]]
    np.testing.assert_allclose(to_np(origin)[1], np.floor(np.array([-1.234, 5.678, -0.001], np.float32) / 0.1) * 0.1)
    np.testing.assert_array_equal(to_np(origin)[0], [0, 0, 0])  # sample 0 has no points


def test_voxelize_is_deterministic(device):
    rng = np.random.default_rng(4)
    points, batch = scene(rng, 5000, batch_count=3)
    feats = torch.tensor(rng.normal(size=(5000, 4)), dtype=torch.float32, device=device)
    args = (torch.tensor(points, dtype=torch.float32, device=device), feats, 0.004)
    kw = dict(batch=torch.tensor(batch, device=device), centroid_offset=True)
    a, pa, oa = voxelize(*args, **kw)
    b, pb, ob = voxelize(*args, **kw)
    assert torch.equal(a.indices, b.indices) and torch.equal(a.features, b.features)
    assert torch.equal(pa, pb) and torch.equal(oa, ob)


def test_voxelize_features_gradient(device):
    rng = np.random.default_rng(5)
    points = torch.tensor(rng.normal(size=(40, 3)) * 0.02, device=device)
    for reduce in ("mean", "max", "first"):
        feats = torch.tensor(rng.normal(size=(40, 2)), device=device, requires_grad=True)
        assert torch.autograd.gradcheck(lambda f: voxelize(points, f, 0.02, reduce=reduce)[0].features, (feats,))


def test_half_precision_features_keep_their_dtype(device):
    points = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.3, 0, 0]], device=device)
    for dtype in (torch.float16, torch.bfloat16):
        feats = torch.tensor([[1.0], [2.0], [4.0]], dtype=dtype, device=device)
        t, _, _ = voxelize(points, feats, 0.1)
        assert t.features.dtype == dtype and t.features.float().flatten().tolist() == [1.5, 4.0]


def test_voxelize_rejects_bad_input(device):
    good = torch.zeros((4, 3), device=device)
    with pytest.raises(ValueError, match="points must be"):
        voxelize(torch.zeros((4, 2), device=device), None, 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(good, None, 0.0)
    with pytest.raises(ValueError, match="features must be"):
        voxelize(good, torch.zeros((3, 1), device=device), 0.1)
    with pytest.raises(ValueError, match="non-finite"):
        voxelize(torch.tensor([[0.0, float("nan"), 0.0]], device=device), None, 0.1)
    with pytest.raises(ValueError, match="below the given origin"):
        voxelize(torch.tensor([[-0.5, 0.0, 0.0]], device=device), None, 0.1, origin=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="batch: 1 ids"):
        voxelize(good, None, 0.1, batch=torch.tensor([0, 1, 2, 0], device=device), batch_size=2)
    # 2**32 + 1 would wrap to the valid id 1 in an int32 cast
    with pytest.raises(ValueError, match=r"batch: values must lie in .*got 0\.\.4294967297"):
        voxelize(good, None, 0.1, batch=torch.tensor([0, 2**32 + 1, 1, 0], device=device), batch_size=2)
    with pytest.raises(ValueError, match="voxels of"):
        voxelize(torch.tensor([[0.0, 0, 0], [200.0, 0, 0]], device=device), None, 0.001)
    with pytest.raises(ValueError, match="origin must have shape"):
        voxelize(good, None, 0.1, batch=torch.tensor([0, 1, 0, 1], device=device), origin=torch.zeros(3, 3))


# ----------------------------------------------------------------------------------------------
# coarsen
# ----------------------------------------------------------------------------------------------
def random_sparse(rng, n, shape, batch_size, channels, device, dtype=torch.float64):
    sites = np.unique(np.concatenate([rng.integers(0, batch_size, size=(n, 1)),
                                      rng.integers(0, shape, size=(n, 3))], 1), axis=0)
    rng.shuffle(sites)  # the ops must not rely on sorted input
    feats = torch.tensor(rng.normal(size=(len(sites), channels)), dtype=dtype, device=device)
    return SparseTensor(feats, torch.tensor(sites, dtype=torch.int32, device=device), shape, batch_size,
                        voxel_size=0.002, origin=torch.tensor([-0.1, 0.2, -0.3], dtype=torch.float64))


@pytest.mark.parametrize("reduce", ["mean", "max"])
def test_coarsen_matches_a_dict_reference(device, reduce):
    rng = np.random.default_rng(6)
    x = random_sparse(rng, 2500, [47, 30, 21], 2, 3, device)
    coarse, f2c = coarsen(x, 10, reduce=reduce)
    fine_sites = to_np(x.indices).astype(np.int64)
    parents = np.concatenate([fine_sites[:, :1], np.floor_divide(fine_sites[:, 1:], 10)], 1)
    groups = group_rows(parents)
    want = np.array(sorted(groups))
    np.testing.assert_array_equal(to_np(coarse.indices), want)
    np.testing.assert_array_equal(to_np(coarse.indices)[to_np(f2c)], parents)
    feats = to_np(x.features)
    np.testing.assert_allclose(to_np(coarse.features),
                               np.stack([reduce_rows(feats, groups[tuple(c)], reduce) for c in want]), atol=1e-12)
    assert coarse.spatial_shape == [5, 3, 3] and coarse.batch_size == 2
    assert coarse.voxel_size == pytest.approx(0.02) and coarse.origin is x.origin
    assert coarse.indice_dict is not x.indice_dict


def test_coarsen_of_voxelize_equals_voxelize_at_the_coarse_size(device):
    rng = np.random.default_rng(7)
    points, batch = scene(rng, 4000)
    pts = torch.tensor(points, device=device)
    b = torch.tensor(batch, device=device)
    fine, p2f, origin = voxelize(pts, None, 0.002, batch=b)
    coarse, f2c = coarsen(fine, 10)
    direct, p2c, _ = voxelize(pts, None, 0.02, batch=b, origin=origin)
    assert torch.equal(coarse.indices, direct.indices)
    assert torch.equal(f2c[p2f], p2c)


@pytest.mark.parametrize("reduce", ["mean", "max"])
def test_coarsen_gradcheck(device, reduce):
    rng = np.random.default_rng(8)
    x = random_sparse(rng, 60, [6, 5, 4], 2, 2, device)
    feats = x.features.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: coarsen(x.replace_feature(f), 2, reduce)[0].features, (feats,))


def test_coarsen_is_deterministic_and_rejects_bad_factor(device):
    rng = np.random.default_rng(9)
    x = random_sparse(rng, 3000, [40, 40, 40], 2, 8, device, dtype=torch.float32)
    a, fa = coarsen(x, 3)
    b, fb = coarsen(x, 3)
    assert torch.equal(a.features, b.features) and torch.equal(a.indices, b.indices) and torch.equal(fa, fb)
    with pytest.raises(ValueError, match="factor"):
        coarsen(x, 0)
    with pytest.raises(ValueError, match="reduce"):
        coarsen(x, 2, reduce="sum")
    outside = SparseTensor(x.features[:2], torch.tensor([[0, 1, 1, 1], [0, 40, 0, 0]], dtype=torch.int32,
                                                        device=device), [40, 40, 40], 2,
                           check_indices=False)  # coarsen's own guard, for tensors built unchecked
    with pytest.raises(ValueError, match="1 sites lie outside spatial_shape"):
        coarsen(outside, 2)


# ----------------------------------------------------------------------------------------------
# lift
# ----------------------------------------------------------------------------------------------
def test_lift_matches_a_brute_force_search(device):
    rng = np.random.default_rng(10)
    fine = random_sparse(rng, 2000, [50, 40, 30], 2, 3, device)
    coarse_all, _ = coarsen(fine, 10)
    # the coarse set the head keeps may lack some parents entirely: drop every fifth coarse voxel
    kept_rows = np.array([i for i in range(len(coarse_all)) if i % 5])
    coarse = SparseTensor(coarse_all.features[kept_rows], coarse_all.indices[kept_rows], coarse_all.spatial_shape, 2,
                          voxel_size=coarse_all.voxel_size, origin=coarse_all.origin)
    subset = rng.random(len(coarse)) < 0.5

    coarse_index = {tuple(c): i for i, c in enumerate(to_np(coarse.indices))}
    fine_sites = to_np(fine.indices).astype(np.int64)
    want_sel, want_par = [], []
    for i, v in enumerate(fine_sites):
        j = coarse_index.get((v[0], *np.floor_divide(v[1:], 10)))
        if j is not None and subset[j]:
            want_sel.append(i)
            want_par.append(j)
    assert 0 < len(want_sel) < len(fine)

    sel, par = lift(fine, coarse, torch.tensor(subset, device=device))  # factor from the voxel sizes
    assert sel.dtype == torch.int64 and par.dtype == torch.int64
    np.testing.assert_array_equal(to_np(sel), want_sel)
    np.testing.assert_array_equal(to_np(par), want_par)
    sel2, par2 = lift(fine, coarse, torch.tensor(np.flatnonzero(subset), device=device), factor=10)
    assert torch.equal(sel, sel2) and torch.equal(par, par2)

    fine_feats = fine.features.clone().requires_grad_(True)
    coarse_feats = coarse.features.clone().requires_grad_(True)
    lifted, sel3, par3 = lift_features(fine.replace_feature(fine_feats), coarse.replace_feature(coarse_feats),
                                       torch.tensor(subset, device=device))
    assert torch.equal(sel3, sel)
    np.testing.assert_array_equal(to_np(lifted.indices), fine_sites[want_sel])
    np.testing.assert_array_equal(to_np(lifted.features), np.concatenate(
        [to_np(fine.features)[want_sel], to_np(coarse.features)[want_par]], 1))
    assert lifted.spatial_shape == fine.spatial_shape and lifted.voxel_size == fine.voxel_size
    lifted.features.sum().backward()
    np.testing.assert_array_equal(to_np(fine_feats.grad).sum(1) > 0, np.isin(np.arange(len(fine)), want_sel))
    np.testing.assert_array_equal(to_np(coarse_feats.grad)[:, 0], np.bincount(want_par, minlength=len(coarse)))


def test_lift_rejects_bad_subsets(device):
    rng = np.random.default_rng(11)
    fine = random_sparse(rng, 100, [20, 20, 20], 1, 1, device)
    coarse, _ = coarsen(fine, 4)
    with pytest.raises(ValueError, match="coarse_subset indices"):
        lift(fine, coarse, torch.tensor([0, len(coarse)], device=device))
    with pytest.raises(ValueError, match="mask must have shape"):
        lift(fine, coarse, torch.ones(len(coarse) + 1, dtype=torch.bool, device=device))
    with pytest.raises(ValueError, match="integer multiple"):
        lift(fine, SparseTensor(coarse.features, coarse.indices, coarse.spatial_shape, 1, voxel_size=0.0075),
             torch.ones(len(coarse), dtype=torch.bool, device=device))
    twice = SparseTensor(coarse.features.repeat(2, 1), coarse.indices.repeat(2, 1), coarse.spatial_shape, 1)
    with pytest.raises(ValueError, match="repeated sites"):
        lift(fine, twice, torch.ones(2 * len(coarse), dtype=torch.bool, device=device), factor=4)


# ----------------------------------------------------------------------------------------------
# window partition
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("window_size, shift", [(4, 0), ((3, 5, 2), 0), (6, 3), (4, (-2, 1, 0))])
def test_window_partition_matches_a_dict_reference(device, window_size, shift):
    rng = np.random.default_rng(12)
    x = random_sparse(rng, 1500, [30, 25, 20], 2, 1, device)
    w = window_partition(x, window_size, shift=shift)
    size = np.broadcast_to(window_size, 3)
    offset = np.broadcast_to(shift, 3)
    sites = to_np(x.indices).astype(np.int64)
    windows = np.concatenate([sites[:, :1], np.floor((sites[:, 1:] + offset) / size).astype(np.int64)], 1)
    groups = group_rows(windows)
    want_coords = sorted(groups)

    assert w.num_windows == len(groups)
    np.testing.assert_array_equal(to_np(w.window_coords), want_coords)
    lookup = {k: i for i, k in enumerate(want_coords)}
    want_id = np.array([lookup[tuple(k)] for k in windows])
    np.testing.assert_array_equal(to_np(w.window_id), want_id)
    want_order = np.concatenate([groups[k] for k in want_coords])
    np.testing.assert_array_equal(to_np(w.order), want_order)  # stable: ascending voxel index inside a window
    counts = np.array([len(groups[k]) for k in want_coords])
    np.testing.assert_array_equal(to_np(w.counts), counts)
    np.testing.assert_array_equal(to_np(w.offsets), np.concatenate([[0], np.cumsum(counts)]))
    assert w.window_id.dtype == w.order.dtype == w.offsets.dtype == torch.int64
    # batch is part of the window: no window mixes samples
    assert all(len({sites[r, 0] for r in groups[k]}) == 1 for k in want_coords)

    padded = to_np(w.padded_index())
    assert padded.shape == (len(groups), counts.max())
    for i, k in enumerate(want_coords):
        np.testing.assert_array_equal(padded[i, :counts[i]], groups[k])
        assert np.all(padded[i, counts[i]:] == -1)
    rank = to_np(w.rank())
    np.testing.assert_array_equal(to_np(w.order)[to_np(w.offsets)[want_id] + rank], np.arange(len(sites)))


def test_window_partition_rejects_bad_sizes(device):
    rng = np.random.default_rng(13)
    x = random_sparse(rng, 50, [10, 10, 10], 1, 1, device)
    with pytest.raises(ValueError, match="window_size"):
        window_partition(x, 0)
    with pytest.raises(ValueError, match="window_size"):
        window_partition(x, (2, 2))
    with pytest.raises(ValueError, match="max_count"):
        window_partition(x, 10).padded_index(max_count=1)
