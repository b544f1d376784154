"""SparseTSDF against a dense numpy TSDF, an analytic plane + sphere scene, and Open3D.

The scene: a square floor patch (z = PLANE_Z, |x|, |y| <= 0.09 m) and a sphere resting near its
middle, seen by cameras of different image sizes and intrinsics; depth is the analytic ray
intersection (z-depth), computed in float64 numpy, independent of the renderer and of Warp.
"""
import subprocess
import sys

import numpy as np
import pytest
from sklearn.neighbors import NearestNeighbors
from _references import reference

from sdt6d_warp.hashmap import HashTableFullError
from sdt6d_warp.tsdf import SparseTSDF, backproject, fuse_point_cloud

PLANE_HALF = 0.09
PLANE_Z = 0.0051  # off the voxel and block faces, so that float ties stay rare
SPHERE_C = np.array([0.012, -0.008, PLANE_Z + 0.032])
SPHERE_R = 0.032
VOXEL = 0.004


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def intrinsics(w, h, f):
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def cameras():
    """Four views, two image sizes and three focal lengths."""
    sizes = [(192, 160), (192, 160), (144, 128), (160, 120)]
    focals = [260.0, 260.0, 200.0, 230.0]
    eyes = [(0.22, 0.05, 0.30), (-0.18, 0.16, 0.28), (0.02, -0.25, 0.26), (-0.10, -0.12, 0.33)]
    Ks = [intrinsics(w, h, f) for (w, h), f in zip(sizes, focals)]
    Ts = [look_at(e, (0.0, 0.0, 0.015)) for e in eyes]
    return Ks, Ts, sizes


def rays(K, T, w, h):
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray_cam = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
    R_c2w = T[:3, :3].T
    centre = -R_c2w @ T[:3, 3]
    return centre, ray_cam @ R_c2w.T


def analytic_depth(K, T, w, h):
    """z-depth of the first hit of plane patch or sphere, 0 where the ray misses both."""
    C, d = rays(K, T, w, h)
    depth = np.full((h, w), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = (PLANE_Z - C[2]) / d[..., 2]
    hit = C + t_plane[..., None] * d
    on_patch = (t_plane > 0) & (np.abs(hit[..., 0]) <= PLANE_HALF) & (np.abs(hit[..., 1]) <= PLANE_HALF)
    depth[on_patch] = t_plane[on_patch]
    oc = C - SPHERE_C
    a = np.sum(d * d, -1)
    b = 2 * np.sum(d * oc, -1)
    c = oc @ oc - SPHERE_R ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t_sphere = (-b - np.sqrt(disc)) / (2 * a)
    sphere_hit = (disc > 0) & (t_sphere > 0)
    depth[sphere_hit] = np.minimum(depth[sphere_hit], t_sphere[sphere_hit])
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    Ks, Ts, sizes = cameras()
    depths = [analytic_depth(K, T, w, h) for K, T, (w, h) in zip(Ks, Ts, sizes)]
    return Ks, Ts, depths


# ---------------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------------
def backproject_np(depth, K, T):
    h, w = depth.shape
    C, d = rays(K, T, w, h)
    valid = depth > 0
    return C + d[valid] * depth[valid, None].astype(np.float64)


def surface_blocks_np(depths, Ks, Ts, block, stride=1):
    """Blocks of the back-projected points: (sure set, set of blocks allowed near boundaries)."""
    sure, maybe = set(), set()
    for depth, K, T in zip(depths, Ks, Ts):
        sub = np.zeros_like(depth)
        sub[::stride, ::stride] = depth[::stride, ::stride]
        q = backproject_np(sub, K, T) / block
        f = np.floor(q).astype(np.int64)
        near = np.abs(q - np.round(q)) < 1e-4
        amb = near.any(1)
        sure |= set(map(tuple, f[~amb]))
        for row, nr in zip(q[amb], near[amb]):
            options = [{int(np.floor(x - 1e-4)), int(np.floor(x + 1e-4))} if n else {int(np.floor(x))}
                       for x, n in zip(row, nr)]
            maybe |= {(a, b, c) for a in options[0] for b in options[1] for c in options[2]}
    return sure, maybe


def dense_tsdf_np(centres, views, tau, blocks_of_view=None, block=None, max_weight=np.inf):
    """TSDF at the given voxel centres, fused view by view in float64.

    blocks_of_view: optional per-view set of block keys; a voxel takes a view's observation only
    if its block is in that view's set (Open3D's per-frame semantics). Returns tsdf, weight and a
    mask of voxels whose value depends on a float tie (pixel rounding at .5, s at -tau)."""
    n = len(centres)
    f = np.zeros(n)
    w = np.zeros(n)
    ambiguous = np.zeros(n, dtype=bool)
    if blocks_of_view is not None:
        keys = [tuple(k) for k in np.floor(centres / block).astype(np.int64)]
    for i, (depth, K, T) in enumerate(views):
        h, wd = depth.shape
        pc = centres @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2] + 0.5
            y = K[1, 1] * pc[:, 1] / z + K[1, 2] + 0.5
        ui, vi = np.floor(x), np.floor(y)
        inside = (z > 0) & (ui >= 0) & (ui < wd) & (vi >= 0) & (vi < h)
        ambiguous |= (z > 0) & ((np.abs(x - np.round(x)) < 2e-3) | (np.abs(y - np.round(y)) < 2e-3))
        d = np.zeros(n)
        d[inside] = depth[vi[inside].astype(int), ui[inside].astype(int)]
        s = d - z
        use = inside & (d > 0) & (s >= -tau)
        ambiguous |= inside & (d > 0) & (np.abs(s + tau) < 1e-5)
        if blocks_of_view is not None:
            use &= np.array([k in blocks_of_view[i] for k in keys])
        phi = np.minimum(s, tau) / tau
        f[use] = (f[use] * w[use] + phi[use]) / (w[use] + 1)
        w[use] = np.minimum(w[use] + 1, max_weight)
    return f, w, ambiguous


def nearest_observation_np(centres, views, tau):
    """Per voxel the smallest positive phi of any view, else the largest non-positive one, else 0
    (nearest pixel, observations with s < -tau skipped, as dense_tsdf_np)."""
    phis = []
    for depth, K, T in views:
        h, wd = depth.shape
        pc = centres @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ui = np.floor(K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2] + 0.5)
            vi = np.floor(K[1, 1] * pc[:, 1] / z + K[1, 2] + 0.5)
        inside = (z > 0) & (ui >= 0) & (ui < wd) & (vi >= 0) & (vi < h)
        d = np.zeros(len(centres))
        d[inside] = depth[vi[inside].astype(int), ui[inside].astype(int)]
        s = d - z
        phi = np.minimum(s, tau) / tau
        phis.append(np.where(inside & (d > 0) & (s >= -tau), phi, np.nan))
    phis = np.stack(phis)
    with np.errstate(invalid="ignore"):
        smallest_free = np.nanmin(np.where(phis > 0, phis, np.inf), 0)
        closest_behind = np.nanmax(np.where(phis <= 0, phis, -np.inf), 0)
    return np.where(np.isfinite(smallest_free), smallest_free,
                    np.where(np.isfinite(closest_behind), closest_behind, 0.0))


def as_np(x):
    if type(x).__module__.startswith("torch"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def voxel_table(volume, min_weight=0.0):
    c, f, w = (as_np(a) for a in volume.voxels(min_weight=min_weight, kind="numpy"))
    return c, f, w


def block_set(volume):
    return set(map(tuple, as_np(volume.block_coords(kind="numpy")).tolist()))


# ---------------------------------------------------------------------------------------------
# fusion against the dense reference
# ---------------------------------------------------------------------------------------------
def test_integrate_views_matches_dense_reference(scene, device):
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)

    # active blocks: exactly the blocks of the back-projected points
    sure, maybe = surface_blocks_np(depths, Ks, Ts, 8 * VOXEL)
    got = block_set(vol)
    assert vol.num_blocks == len(got) > 30
    assert sure <= got, f"{len(sure - got)} blocks with depth points are missing"
    assert got <= sure | maybe, f"{len(got - sure - maybe)} blocks hold no depth point"

    # every voxel of every active block against the dense float64 fusion
    c, f, w = voxel_table(vol)
    assert len(c) == vol.num_blocks * 512
    g = np.round(c / VOXEL - 0.5)
    np.testing.assert_allclose(c, (g + 0.5) * VOXEL, atol=1e-6)  # centres at (i + 0.5) * voxel
    ref_f, ref_w, amb = dense_tsdf_np((g + 0.5) * VOXEL, list(zip(depths, Ks, Ts)), 8 * VOXEL)
    assert amb.mean() < 0.05
    ok = ~amb
    np.testing.assert_array_equal(w[ok], ref_w[ok])
    np.testing.assert_allclose(f[ok], ref_f[ok], atol=2e-5)
    assert (ref_w > 0).sum() > 0.3 * len(ref_w)  # the comparison covers observed voxels
    assert (ref_f[ref_w > 0] < 0).any() and (ref_f[ref_w > 0] > 0).any()

    # the nearest observation: free space first, else the negative phi closest to zero
    near = as_np(vol.nearest_observations(min_weight=0.0, kind="numpy"))
    ref_near = nearest_observation_np((g + 0.5) * VOXEL, list(zip(depths, Ks, Ts)), 8 * VOXEL)
    np.testing.assert_allclose(near[ok], ref_near[ok], atol=2e-5)
    assert (ref_near[ok & (ref_w > 0)] != ref_f[ok & (ref_w > 0)]).mean() > 0.05  # not the average

    # voxels(min_weight) lists exactly the observed ones; to_points_sdf joins them
    c1, f1, w1 = (as_np(a) for a in vol.voxels(min_weight=1.0))
    assert len(c1) == int((w >= 1).sum()) and (w1 >= 1).all()
    p = as_np(vol.to_points_sdf())
    np.testing.assert_array_equal(p, np.concatenate([c1, f1[:, None]], 1))


def test_integrate_per_view_has_open3d_semantics(scene, device):
    """integrate() one view at a time updates only the blocks that view touches."""
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    for d, K, T in zip(depths, Ks, Ts):
        vol.integrate(d, K, T, depth_scale=1.0)
    per_view = []
    for d, K, T in zip(depths, Ks, Ts):
        sure, maybe = surface_blocks_np([d], [K], [T], 8 * VOXEL)
        per_view.append(sure | maybe)
    c, f, w = voxel_table(vol)
    ref_f, ref_w, amb = dense_tsdf_np(c.astype(np.float64), list(zip(depths, Ks, Ts)), 8 * VOXEL,
                                      blocks_of_view=per_view, block=8 * VOXEL)
    # a view's block set is known exactly except at boundary ties: ignore voxels of those blocks
    keys = np.floor(c / (8 * VOXEL)).astype(np.int64)
    tie_blocks = set()
    for d, K, T in zip(depths, Ks, Ts):
        sure, maybe = surface_blocks_np([d], [K], [T], 8 * VOXEL)
        tie_blocks |= maybe - sure
    tie = np.array([tuple(k) in tie_blocks for k in keys])
    ok = ~amb & ~tie
    assert ok.mean() > 0.9
    np.testing.assert_array_equal(w[ok], ref_w[ok])
    np.testing.assert_allclose(f[ok], ref_f[ok], atol=2e-5)
    # and it differs from the all-views semantics, where early views reach later blocks
    joint = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    joint.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    assert voxel_table(joint)[2].sum() > w.sum()


def test_max_weight_caps_the_running_average(scene, device):
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=4000, device=device, max_weight=2.0)
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    c, f, w = voxel_table(vol)
    ref_f, ref_w, amb = dense_tsdf_np(c.astype(np.float64), list(zip(depths, Ks, Ts)), 8 * VOXEL, max_weight=2.0)
    assert w.max() == 2.0
    np.testing.assert_array_equal(w[~amb], ref_w[~amb])
    np.testing.assert_allclose(f[~amb], ref_f[~amb], atol=2e-5)


# ---------------------------------------------------------------------------------------------
# the analytic surface
# ---------------------------------------------------------------------------------------------
def true_distance(p):
    d_sphere = np.abs(np.linalg.norm(p - SPHERE_C, axis=1) - SPHERE_R)
    outside = np.maximum(np.abs(p[:, :2]) - PLANE_HALF, 0.0)
    d_plane = np.sqrt((p[:, 2] - PLANE_Z) ** 2 + np.sum(outside ** 2, 1))
    return np.minimum(d_sphere, d_plane)


def visible_surface_samples(depths, Ks, Ts):
    """Dense samples of the surface seen by at least one camera: its back-projected pixels,
    thinned to one per 1 mm cell, away from the patch rim and the sphere's contact ring."""
    pts = np.concatenate([backproject_np(d, K, T) for d, K, T in zip(depths, Ks, Ts)])
    cells = np.unique(np.floor(pts / 0.001).astype(np.int64), axis=0, return_index=True)[1]
    pts = pts[cells]
    keep = (np.abs(pts[:, :2]) < PLANE_HALF - 2 * VOXEL).all(1)
    # where sphere and floor meet, the true surface has a crease narrower than a voxel
    keep &= np.linalg.norm(pts[:, :2] - SPHERE_C[:2], axis=1) > 0.012
    return pts[keep]


@pytest.mark.parametrize("activation", ["band", "surface"])
def test_extracted_surface_lies_on_the_analytic_surface(scene, device, activation):
    """Zero crossings against the true plane and sphere, at the default band of 8 voxels (as
    large as the sphere's radius, so views see the sphere's far side and the floor under it
    through the sphere): every point within half a voxel of the surface."""
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=8000, device=device, activation=activation)
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    points, normals = (as_np(a) for a in vol.extract_point_cloud(weight_threshold=1.0))
    assert len(points) > 2000
    dist = true_distance(points.astype(np.float64))
    far = int((dist > 0.5 * VOXEL).sum())
    assert far == 0, f"{far} points farther than half a voxel, up to {dist.max() / VOXEL:.2f} voxel"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    # normals point to the free side: up on the floor, outward on the sphere
    on_floor = (np.abs(points[:, 2] - PLANE_Z) < 1e-3) & (np.linalg.norm(points[:, :2] - SPHERE_C[:2], axis=1) > 0.04)
    assert np.median(normals[on_floor, 2]) > 0.9
    radial = points - SPHERE_C
    on_sphere = (np.abs(np.linalg.norm(radial, axis=1) - SPHERE_R) < 1e-3) & (points[:, 2] > SPHERE_C[2] - 0.01)
    radial = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.median(np.sum(normals[on_sphere] * radial[on_sphere], 1)) > 0.9

    from scipy.spatial import cKDTree

    samples = visible_surface_samples(depths, Ks, Ts)
    near, _ = cKDTree(points).query(samples)
    covered = (near <= VOXEL).mean()
    assert covered >= 0.99, f"{100 * covered:.2f}% of the visible surface within one voxel"


def test_averaged_tsdf_field_extraction(scene, device):
    """field="tsdf" extracts Open3D's averaged zero set: on the surface in the median, and it is
    exactly the zero set of the values voxels() returns (crossings between sign changes)."""
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=8000, device=device)
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    points, normals = (as_np(a) for a in vol.extract_point_cloud(field="tsdf", max_step=8.0))
    assert len(points) > 2000
    dist = true_distance(points.astype(np.float64))
    assert np.median(dist) < 0.25 * VOXEL
    # away from the sphere's shadow every view agrees, so the average is exact there too
    open_floor = np.linalg.norm(points[:, :2] - SPHERE_C[:2], axis=1) > SPHERE_R + 8 * VOXEL * 2
    assert open_floor.sum() > 300 and dist[open_floor].max() < 0.5 * VOXEL
    with pytest.raises(ValueError, match="field must be"):
        vol.extract_point_cloud(field="mean")


def test_extraction_crosses_block_borders(scene, device):
    """Zero crossings on edges that join two blocks are extracted (found through the table)."""
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, trunc_voxels=4.0, max_blocks=8000, device=device, activation="band")
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    points = as_np(vol.extract_point_cloud()[0]).astype(np.float64)
    L = 8
    g = points / VOXEL - 0.5  # integer on two axes, fractional on the edge's axis
    frac = np.abs(g - np.round(g)) > 1e-3
    single = frac.sum(1) == 1
    assert single.mean() > 0.99
    lower = np.floor(g[single][frac[single]]).astype(int)
    across = (lower % L) == L - 1
    assert across.sum() > 50
    assert np.median(true_distance(points[single][across])) < 0.25 * VOXEL


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
def test_invalid_depth_is_ignored(scene, device):
    Ks, Ts, depths = scene
    rng = np.random.default_rng(1)
    dirty, clean = [], []
    for d in depths:
        d = d.copy()
        pick = rng.random(d.shape)
        bad = d.copy()
        bad[pick < 0.05] = np.nan
        bad[(pick >= 0.05) & (pick < 0.10)] = np.inf
        bad[(pick >= 0.10) & (pick < 0.15)] = 7.5  # beyond depth_max
        bad[(pick >= 0.15) & (pick < 0.20)] = -0.3
        d[pick < 0.20] = 0.0
        dirty.append(bad)
        clean.append(d)
    a = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    a.integrate_views(dirty, Ks, Ts, depth_scale=1.0, depth_max=3.0)
    b = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    b.integrate_views(clean, Ks, Ts, depth_scale=1.0, depth_max=3.0)
    assert block_set(a) == block_set(b)
    ca, fa, wa = voxel_table(a, 1.0)
    cb, fb, wb = voxel_table(b, 1.0)
    oa, ob = np.lexsort(ca.T), np.lexsort(cb.T)
    np.testing.assert_array_equal(ca[oa], cb[ob])
    np.testing.assert_array_equal(fa[oa], fb[ob])
    np.testing.assert_array_equal(wa[oa], wb[ob])
    assert np.isfinite(fa).all()


def test_masks_drop_pixels(scene, device):
    Ks, Ts, depths = scene
    masks = [np.ones(d.shape, dtype=bool) for d in depths]
    masks[0][:, : depths[0].shape[1] // 2] = False
    a = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    a.integrate_views(depths, Ks, Ts, depth_scale=1.0, masks=masks)
    cut = [d.copy() for d in depths]
    cut[0][~masks[0]] = 0.0
    b = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    b.integrate_views(cut, Ks, Ts, depth_scale=1.0)
    assert block_set(a) == block_set(b)
    np.testing.assert_array_equal(voxel_table(a)[1][np.lexsort(voxel_table(a)[0].T)],
                                  voxel_table(b)[1][np.lexsort(voxel_table(b)[0].T)])


def test_uint16_and_depth_scale(scene, device):
    Ks, Ts, depths = scene
    mm = [np.round(d * 1000).astype(np.uint16) for d in depths]
    a = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    a.integrate_views(mm, Ks, Ts)  # default depth_scale 1000: uint16 millimetres
    b = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    b.integrate_views([m.astype(np.float64) / 1000.0 for m in mm], Ks, Ts, depth_scale=1.0)
    c = SparseTSDF(VOXEL, max_blocks=4000, device=device)  # BOP-style 0.1 mm units
    c.integrate_views([np.round(d * 10000).astype(np.int32) for d in depths], Ks, Ts, depth_scale=10000.0)
    assert block_set(a) == block_set(b)
    ca, fa, wa = voxel_table(a)
    cb, fb, wb = voxel_table(b)
    np.testing.assert_array_equal(ca, cb)
    np.testing.assert_array_equal(wa, wb)
    np.testing.assert_allclose(fa, fb, atol=1e-6)
    cc, fc, wc = voxel_table(c, 1.0)
    assert abs(len(cc) - int((wa >= 1).sum())) < 0.02 * len(cc)


def test_stack_list_and_view_order_agree(scene, device):
    Ks, Ts, _ = scene
    K = Ks[0]
    depths = [analytic_depth(K, T, 96, 80) for T in Ts]
    a = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    a.integrate_views(np.stack(depths), K, np.stack(Ts), depth_scale=1.0)  # (V, H, W), shared K
    b = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    order = [2, 0, 3, 1]
    b.integrate_views([depths[i] for i in order], [K] * 4, [Ts[i] for i in order], depth_scale=1.0)
    assert block_set(a) == block_set(b)
    ca, fa, wa = voxel_table(a)
    cb, fb, wb = voxel_table(b)
    oa, ob = np.lexsort(ca.T), np.lexsort(cb.T)
    np.testing.assert_array_equal(wa[oa], wb[ob])
    np.testing.assert_allclose(fa[oa], fb[ob], atol=1e-5)  # a running mean: order changes rounding only


def test_repeated_calls_reuse_buffers_and_accumulate(scene, device):
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    vol.integrate_views(depths[:2], Ks[:2], Ts[:2], depth_scale=1.0)
    n1 = vol.num_blocks
    vol.integrate_views(depths[2:], Ks[2:], Ts[2:], depth_scale=1.0)
    assert vol.num_blocks >= n1
    sure, maybe = surface_blocks_np(depths, Ks, Ts, 8 * VOXEL)
    assert sure <= block_set(vol) <= sure | maybe
    vol.reset()
    assert vol.num_blocks == 0 and len(voxel_table(vol)[0]) == 0
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    fresh = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    fresh.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    assert block_set(vol) == block_set(fresh)
    ca, fa, _ = voxel_table(vol)
    cb, fb, _ = voxel_table(fresh)
    oa, ob = np.lexsort(ca.T), np.lexsort(cb.T)
    np.testing.assert_array_equal(fa[oa], fb[ob])


def test_band_activation_covers_the_truncation_band(scene, device):
    Ks, Ts, depths = scene
    surf = SparseTSDF(VOXEL, max_blocks=8000, device=device, activation="surface")
    surf.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    band = SparseTSDF(VOXEL, max_blocks=8000, device=device, activation="band", pixel_stride=2)
    band.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    tau, block = 8 * VOXEL, 8 * VOXEL
    got = block_set(band)
    # every block touched by a sampled ray segment [d - tau, d + tau] (sampled finely here)
    expected_sure, boxes_lo, seg_a, seg_b = set(), [], [], []
    for d, K, T in zip(depths, Ks, Ts):
        h, w = d.shape
        C, r = rays(K, T, w, h)
        sub = np.zeros_like(d, dtype=bool)
        sub[::2, ::2] = True
        sel = sub & (d > 0)
        dd = d[sel].astype(np.float64)
        rr = r[sel]
        ts = np.linspace(-tau, tau, 97)
        q = (C + rr[:, None, :] * (dd[:, None, None] + ts[None, :, None])) / block
        near = (np.abs(q - np.round(q)) < 1e-4).any(-1)
        expected_sure |= set(map(tuple, np.floor(q[~near]).astype(np.int64)))
        seg_a.append(C + rr * (dd - tau)[:, None])
        seg_b.append(C + rr * (dd + tau)[:, None])
    assert expected_sure <= got
    assert block_set(surf) <= got
    # and no block that no segment comes near (slab test of each block box against all segments)
    a = np.concatenate(seg_a) / block
    b = np.concatenate(seg_b) / block
    for key in got:
        lo = np.array(key, dtype=np.float64) - 1e-3
        hi = lo + 1.0 + 2e-3
        dirn = b - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - a) / dirn
            t2 = (hi - a) / dirn
        tmin = np.where(dirn == 0, np.where((a >= lo) & (a <= hi), -np.inf, np.inf), np.minimum(t1, t2)).max(1)
        tmax = np.where(dirn == 0, np.where((a >= lo) & (a <= hi), np.inf, -np.inf), np.maximum(t1, t2)).min(1)
        assert ((tmin <= tmax) & (tmax >= 0) & (tmin <= 1)).any(), f"block {key} touches no ray segment"


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------
def _patch(depth, size=6):
    out = np.zeros_like(depth)
    h, w = out.shape
    out[h // 2:h // 2 + size, w // 2:w // 2 + size] = depth[h // 2:h // 2 + size, w // 2:w // 2 + size]
    return out


def _same_volume(a, b):
    assert a.num_blocks == b.num_blocks and block_set(a) == block_set(b)
    ca, fa, wa = voxel_table(a)
    cb, fb, wb = voxel_table(b)
    oa, ob = np.lexsort(ca.T), np.lexsort(cb.T)
    np.testing.assert_array_equal(ca[oa], cb[ob])
    np.testing.assert_array_equal(fa[oa], fb[ob])
    np.testing.assert_array_equal(wa[oa], wb[ob])
    np.testing.assert_array_equal(as_np(a.nearest_observations(0.0, kind="numpy"))[oa],
                                  as_np(b.nearest_observations(0.0, kind="numpy"))[ob])


def test_block_table_grows_and_loses_nothing(scene, device):
    # a long sequence into a table of 4 blocks: it grows (rehashing what it holds) as often as
    # needed, and ends equal to a volume that had room from the start
    Ks, Ts, depths = scene
    grown = SparseTSDF(VOXEL, initial_blocks=4, device=device)
    roomy = SparseTSDF(VOXEL, initial_blocks=4000, device=device)
    for vol in (grown, roomy):
        vol.integrate(_patch(depths[0]), Ks[0], Ts[0], depth_scale=1.0)
        for i in range(len(depths)):
            vol.integrate(depths[i], Ks[i], Ts[i], depth_scale=1.0)  # per view: only touched blocks update
        vol.integrate_views(depths[::-1], Ks[::-1], Ts[::-1], depth_scale=1.0)
    assert grown.block_capacity >= grown.num_blocks > 4 * 4  # grew more than twice
    assert roomy.block_capacity == 4000
    _same_volume(grown, roomy)
    pa, na = (as_np(x) for x in grown.extract_point_cloud(kind="numpy"))
    pb, nb = (as_np(x) for x in roomy.extract_point_cloud(kind="numpy"))
    oa, ob = np.lexsort(pa.T), np.lexsort(pb.T)
    np.testing.assert_array_equal(pa[oa], pb[ob])
    np.testing.assert_array_equal(na[oa], nb[ob])


def test_full_table_raises_with_the_needed_count_and_keeps_the_volume(scene, device):
    # max_blocks is the hard cap: past it the call raises before writing anything
    Ks, Ts, depths = scene
    big = SparseTSDF(VOXEL, device=device)
    big.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    needed = big.num_blocks
    small = SparseTSDF(VOXEL, max_blocks=needed // 3, initial_blocks=2, device=device)
    small.integrate(_patch(depths[1]), Ks[1], Ts[1], depth_scale=1.0)
    before = SparseTSDF(VOXEL, device=device)
    before.integrate(_patch(depths[1]), Ks[1], Ts[1], depth_scale=1.0)
    for _ in range(2):  # and again: the failed call left nothing behind
        with pytest.raises(HashTableFullError, match=rf"needs {needed} blocks .*max_blocks={needed // 3}.*"
                                                     rf"max_blocks >= {needed}.*volume is unchanged"):
            small.integrate_views(depths, Ks, Ts, depth_scale=1.0)
        _same_volume(small, before)
    # out-of-range samples raise and keep the volume too
    far = np.array(Ts[0], dtype=np.float64).copy()
    far[:3, 3] += [0.0, 0.0, -1e6]
    with pytest.raises(ValueError, match="outside the block grid's coordinate range.*unchanged"):
        small.integrate(depths[0], Ks[0], far, depth_scale=1.0)
    _same_volume(small, before)
    # still usable without reset()
    for vol in (small, before):
        vol.integrate_views([_patch(depths[0])], Ks[:1], Ts[:1], depth_scale=1.0)
    _same_volume(small, before)


def test_depth_units_trap(scene, device):
    # float metres with Open3D's default depth_scale 1000 fuse 1000x too near: warned about;
    # depth_scale=None means metres
    import warnings

    from sdt6d_warp.tsdf import DepthUnitsWarning

    torch = pytest.importorskip("torch")

    Ks, Ts, depths = scene
    tdev = "cpu" if device == "cpu" else "cuda:0"
    for depth in (depths[0], torch.as_tensor(depths[0], device=tdev)):
        with pytest.warns(DepthUnitsWarning, match="depth_scale=1.0"):
            SparseTSDF(VOXEL, device=device).integrate(depth, Ks[0], Ts[0], depth_min=0.0)
    with pytest.warns(DepthUnitsWarning):
        SparseTSDF(VOXEL, device=device).integrate_views(depths, Ks, Ts)
    with pytest.warns(DepthUnitsWarning):
        backproject(depths[0], Ks[0], Ts[0], depth_max=3e3, device=device)
    # the same scene in float millimetres is what depth_scale 1000 means: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", DepthUnitsWarning)
        p = as_np(backproject(depths[0] * 1000.0, Ks[0], Ts[0], device=device))
        np.testing.assert_allclose(p, backproject_np(depths[0], Ks[0], Ts[0]), atol=2e-6)
        # None: metres, against the numpy back-projection
        p = as_np(backproject(depths[0], Ks[0], Ts[0], depth_scale=None, device=device))
        np.testing.assert_allclose(p, backproject_np(depths[0], Ks[0], Ts[0]), atol=1e-6)
        a = SparseTSDF(VOXEL, device=device)
        a.integrate_views(depths, Ks, Ts, depth_scale=None)
        sure, maybe = surface_blocks_np(depths, Ks, Ts, 8 * VOXEL)
        assert sure <= block_set(a) <= sure | maybe
    with pytest.raises(ValueError, match=r"depth_scale=None means float depth in metres, but depth holds uint16"):
        backproject(np.round(depths[0] * 1000).astype(np.uint16), Ks[0], Ts[0], depth_scale=None)


def test_default_storage_is_small():
    # the block table starts at 1 << 12 blocks of 12 bytes per voxel (6 KiB at L = 8), not the
    # 192 MiB of 1 << 15 blocks allocated up front; measured as resident memory of the process
    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096

    start = rss()
    vol = SparseTSDF(0.002)
    grown = rss() - start
    assert vol.block_capacity == 1 << 12
    assert vol.memory_bytes == pytest.approx((1 << 12) * 512 * 12, rel=0.1)  # 24 MiB and the tables
    assert grown < 48 * 2**20


def test_bad_arguments_are_named(scene):
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=100)
    with pytest.raises(ValueError, match="voxel_size"):
        SparseTSDF(0.0)
    with pytest.raises(ValueError, match="voxel_size"):
        SparseTSDF(-0.01)
    with pytest.raises(ValueError, match="activation"):
        SparseTSDF(VOXEL, activation="dense")
    with pytest.raises(ValueError, match="K must be a 3x3"):
        vol.integrate(depths[0], np.eye(4), Ts[0])
    with pytest.raises(ValueError, match=r"Ks\[1\] must be a pinhole"):
        bad = [K.copy() for K in Ks]
        bad[1][2, 2] = 2.0
        vol.integrate_views(depths, bad, Ts)
    with pytest.raises(ValueError, match=r"Ts\[2\] must be a rigid"):
        bad = [T.copy() for T in Ts]
        bad[2][:3, :3] *= 1.1
        vol.integrate_views(depths, Ks, bad)
    with pytest.raises(ValueError, match="T_w2c must be a 4x4"):
        vol.integrate(depths[0], Ks[0], Ts[0][:3])
    with pytest.raises(ValueError, match=r"Ts must have shape \(4, 4, 4\)"):
        vol.integrate_views(depths, Ks, Ts[:3])
    with pytest.raises(ValueError, match="depth must be a 2D"):
        vol.integrate(depths[0][None], Ks[0], Ts[0])
    with pytest.raises(ValueError, match=r"depths\[0\] must hold numbers"):
        vol.integrate_views([depths[0] > 0] + depths[1:], Ks, Ts)
    with pytest.raises(ValueError, match="depth_scale"):
        vol.integrate(depths[0], Ks[0], Ts[0], depth_scale=0.0)
    with pytest.raises(ValueError, match="max_step"):
        vol.extract_point_cloud(max_step=0.0)
    with pytest.raises(ValueError, match="masks must match"):
        vol.integrate_views(depths, Ks, Ts, masks=[np.ones((3, 3), bool)] * 4)


def test_import_does_not_pull_torch():
    code = "import sys, sdt6d_warp.tsdf; assert 'torch' not in sys.modules, 'torch imported'; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


# ---------------------------------------------------------------------------------------------
# array kinds and devices
# ---------------------------------------------------------------------------------------------
def test_torch_in_torch_out(scene, device):
    torch = pytest.importorskip("torch")
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    vol.integrate_views([torch.from_numpy(d).to(device) for d in depths], Ks, Ts, depth_scale=1.0)
    c, f, w = vol.voxels()
    assert all(isinstance(x, torch.Tensor) and x.device.type == torch.device(device).type for x in (c, f, w))
    p, n = vol.extract_point_cloud()
    assert isinstance(p, torch.Tensor) and p.shape[1] == 3 and n.shape == p.shape
    ref = SparseTSDF(VOXEL, max_blocks=4000, device=device)
    ref.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    rc, rf, rw = ref.voxels()
    oa, ob = np.lexsort(as_np(c).T), np.lexsort(rc.T)
    np.testing.assert_array_equal(as_np(f)[oa], rf[ob])
    pts = vol.to_points_sdf()
    assert isinstance(pts, torch.Tensor) and tuple(pts.shape) == (len(rc), 4)


def test_cpu_cuda_parity(scene, cuda_device):
    """The CPU and CUDA builds may round differently (CUDA contracts a*b+c into one FMA), so a
    back-projected point or a voxel's projection that lands within an ulp of a block or pixel
    boundary may go the other way. Such cases must stay rare and isolated: at most 0.1% of
    the blocks, voxels and extracted points differ, and everything else agrees to 1e-5."""
    Ks, Ts, depths = scene
    out = {}
    for dev in ("cpu", cuda_device):
        for activation in ("surface", "band"):
            vol = SparseTSDF(VOXEL, max_blocks=8000, device=dev, activation=activation)
            vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
            c, f, w = voxel_table(vol)
            pts = as_np(vol.extract_point_cloud(kind="numpy")[0])
            out[dev, activation] = (block_set(vol), c, f, w, pts)
    for activation in ("surface", "band"):
        (ba, ca, fa, wa, pa), (bb, cb, fb, wb, pb) = out["cpu", activation], out[cuda_device, activation]
        assert len(ba ^ bb) <= max(1, 1e-3 * len(ba)), f"{activation}: {len(ba ^ bb)} of {len(ba)} blocks differ"
        # voxels present in both, matched by coordinate
        ka = {tuple(v): i for i, v in enumerate(ca.tolist())}
        pairs = np.array([(ka[tuple(v)], j) for j, v in enumerate(cb.tolist()) if tuple(v) in ka])
        assert len(pairs) >= (1 - 1e-3) * max(len(ca), len(cb))
        df = np.abs(fa[pairs[:, 0]] - fb[pairs[:, 1]])
        dw = np.abs(wa[pairs[:, 0]] - wb[pairs[:, 1]])
        bad = (df > 1e-5) | (dw > 1e-5)
        assert bad.sum() <= max(1, 1e-3 * len(pairs)), f"{activation}: {bad.sum()} of {len(pairs)} voxels differ"
        assert abs(len(pa) - len(pb)) <= max(1, 1e-3 * len(pa))
        # every extracted point has a twin on the other device, except the rare boundary cases
        d = NearestNeighbors(n_neighbors=1).fit(pb).kneighbors(pa)[0][:, 0]
        assert (d > 1e-5).sum() <= max(1, 1e-3 * len(pa)), f"{activation}: {(d > 1e-5).sum()} points without a twin"


# ---------------------------------------------------------------------------------------------
# back-projection
# ---------------------------------------------------------------------------------------------
def test_backproject_and_fuse_point_cloud(scene, device):
    Ks, Ts, depths = scene
    p = as_np(backproject(depths[0], Ks[0], Ts[0], depth_scale=1.0, device=device))
    np.testing.assert_allclose(p, backproject_np(depths[0], Ks[0], Ts[0]), atol=1e-6)
    assert true_distance(p.astype(np.float64)).max() < 1e-5
    allp = as_np(fuse_point_cloud(depths, Ks, Ts, depth_scale=1.0, device=device))
    ref = np.concatenate([backproject_np(d, K, T) for d, K, T in zip(depths, Ks, Ts)])
    np.testing.assert_allclose(allp, ref, atol=1e-6)
    # voxel means: one point per occupied voxel, the mean of its points
    vs = 0.005
    down = as_np(fuse_point_cloud(depths, Ks, Ts, depth_scale=1.0, voxel_size=vs, device=device))
    keys, inverse = np.unique(np.floor(ref / vs).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    means = np.zeros((len(keys), 3))
    np.add.at(means, inverse, ref)
    means /= np.bincount(inverse)[:, None]
    assert len(down) == len(keys)
    got = down[np.lexsort(np.floor(down / vs).astype(np.int64).T)]
    want = means[np.lexsort(keys.T)]
    np.testing.assert_allclose(got, want, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Open3D
# ---------------------------------------------------------------------------------------------
def test_agrees_with_open3d_voxel_block_grid(scene):
    """Every view updates every block in both (Open3D: the union of the views' blocks passed to
    each frame's integrate), so voxels present in both must hold the same TSDF and weight."""
    o3d = reference("open3d")
    o3c = o3d.core
    Ks, Ts, depths = scene
    vol = SparseTSDF(VOXEL, max_blocks=8000, activation="band")
    vol.integrate_views(depths, Ks, Ts, depth_scale=1.0)
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=VOXEL, block_resolution=8, block_count=8000, device=o3c.Device("CPU:0"))
    shift = np.eye(4)
    shift[:3, 3] = 0.5 * VOXEL  # Open3D samples voxel g at g * voxel, this module at (g + 0.5) * voxel
    frames = []
    for d, K, T in zip(depths, Ks, Ts):
        K_o3d = K.copy()
        K_o3d[:2, 2] += 0.5  # Open3D truncates the projected coordinate; this module rounds it
        frames.append((o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))), o3c.Tensor(K_o3d),
                       o3c.Tensor(T @ shift)))
    blocks = np.unique(np.concatenate([grid.compute_unique_block_coordinates(img, Ko, To, 1.0, 3.0, 8.0).numpy()
                                       for img, Ko, To in frames]), axis=0)
    union = o3c.Tensor(blocks.astype(np.int32))
    for img, Ko, To in frames:
        grid.integrate(union, img, Ko, To, 1.0, 3.0, 8.0)
    voxel_coords, voxel_idx = grid.voxel_coordinates_and_flattened_indices()
    o_key = np.round(voxel_coords.numpy() / VOXEL).astype(np.int64)
    o_tsdf = grid.attribute("tsdf").reshape((-1,))[voxel_idx].numpy()
    o_w = grid.attribute("weight").reshape((-1,))[voxel_idx].numpy()
    c, f, w = voxel_table(vol, 0.0)
    key = np.round(c / VOXEL - 0.5).astype(np.int64)
    both_keys, ia, ib = np.intersect1d(_pack(key), _pack(o_key), return_indices=True)
    assert len(both_keys) > 0.8 * len(key)
    observed = (w[ia] > 0) | (o_w[ib] > 0)
    assert observed.sum() > 0.3 * len(key)
    # Open3D's bounds test keeps projected coordinates u' = u + 0.5 <= W - 1, so it drops the
    # outer half pixel of the last column and row, which rounding assigns to them here
    centres = c[ia][observed].astype(np.float64)
    edge = np.zeros(len(centres), dtype=bool)
    for d, K, T in zip(depths, Ks, Ts):
        h, wd = d.shape
        pc = centres @ T[:3, :3].T + T[:3, 3]
        u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
        v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        edge |= ((u > wd - 1.5 - 1e-3) & (u < wd - 0.5 + 1e-3)) | ((v > h - 1.5 - 1e-3) & (v < h - 0.5 + 1e-3))
    same_w = w[ia][observed] == o_w[ib][observed]
    close = np.abs(f[ia][observed] - o_tsdf[ib][observed]) < 1e-4
    assert edge.mean() < 0.05
    assert same_w[~edge].mean() > 0.9995
    assert close[~edge].mean() > 0.9995


def _pack(keys):
    k = keys + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
