"""Ray-cast depth against analytic depth: a tilted plane, a sphere, views of different sizes."""
import numpy as np
import pytest
import trimesh

from sdt6d_warp.data.render import MeshScene, look_at, render_depth


def intrinsics(w, h, f):
    return np.array([[f, 0.0, (w - 1) / 2 + 3.25], [0.0, f * 1.01, (h - 1) / 2 - 2.5], [0.0, 0.0, 1.0]])


def pixel_rays_world(K, T_w2c, w, h):
    """Unit-z camera rays of every pixel centre (integer coordinates) in world axes, and the centre."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], -1)
    rays_cam = pix @ np.linalg.inv(K).T
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    return rays_cam @ R, -R.T @ t  # rows: R^T ray


def test_look_at_axes():
    T = look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[2], [-1, 0, 0], atol=1e-12)  # forward towards the target
    np.testing.assert_allclose(R[1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0.0, 0.5] + T[:3, 3], 0, atol=1e-12)
    top = look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])  # parallel to up: still a rotation
    np.testing.assert_allclose(top[:3, :3] @ top[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(top[2, :3], [0, 0, -1], atol=1e-12)


def test_plane_depth_matches_analytic(device):
    # a large tilted plane n.x = d, two cameras of different image sizes in one launch
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 0.02
    a = np.cross(n, [1.0, 0.0, 0.0]); a /= np.linalg.norm(a)
    b = np.cross(n, a)
    p0 = n * d
    corners = np.array([p0 + 5 * (sa * a + sb * b) for sa, sb in [(-1, -1), (1, -1), (1, 1), (-1, 1)]])
    scene = MeshScene(corners, np.array([[0, 1, 2], [0, 2, 3]]), np.array([7, 7]), device=device)
    sizes = [(64, 48), (37, 29)]
    Ks = np.stack([intrinsics(64, 48, 60.0), intrinsics(37, 29, 30.0)])
    Ts = np.stack([look_at([0.3, -0.2, 0.9], [0.0, 0.05, 0.0]), look_at([-0.4, 0.1, 0.6], [0.05, 0.0, 0.0])])
    depths, ids = render_depth(scene, Ks, Ts, sizes)
    for c, (w, h) in enumerate(sizes):
        rays, origin = pixel_rays_world(Ks[c], Ts[c], w, h)
        s = (d - origin @ n) / (rays @ n)  # ray parameter for unit-z rays = z-depth
        assert depths[c].shape == (h, w) and depths[c].dtype == np.float32
        np.testing.assert_allclose(depths[c], s, rtol=0, atol=2e-5)
        assert (ids[c] == 7).all()


def test_sphere_depth_and_silhouette(device):
    radius, centre = 0.1, np.array([0.02, -0.01, 0.05])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    verts = sphere.vertices + centre
    floor = np.array([[-1, -1, -0.2], [1, -1, -0.2], [1, 1, -0.2], [-1, 1, -0.2]], dtype=float)
    V = np.concatenate([verts, floor])
    F = np.concatenate([sphere.faces, np.array([[0, 1, 2], [0, 2, 3]]) + len(verts)])
    inst = np.concatenate([np.full(len(sphere.faces), 3), [-1, -1]]).astype(np.int32)
    scene = MeshScene(V, F, inst, device=device)
    w, h = 80, 60
    K = intrinsics(w, h, 90.0)
    T = look_at([0.25, 0.3, 0.45], centre)
    depths, ids = render_depth(scene, K[None], T[None], [(w, h)])
    rays, origin = pixel_rays_world(K, T, w, h)
    oc = origin - centre
    A = np.einsum("hwi,hwi->hw", rays, rays)
    B = 2 * rays @ oc
    disc = B * B - 4 * A * (oc @ oc - radius**2)
    hit = disc > 0
    s = np.where(hit, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), 0.0)
    # cosine of incidence on the true sphere; facets differ from it only near the silhouette
    p = origin + rays * s[..., None]
    cos_inc = np.abs(np.einsum("hwi,hwi->hw", (p - centre) / radius, rays / np.sqrt(A)[..., None]))
    clear = hit & (cos_inc > 0.3)
    assert clear.sum() > 500
    # facets lie inside the sphere, by at most `sag` along their normals: the rendered surface is
    # behind the true one by between 0 and sag / cos(incidence) along the ray
    tri = sphere.vertices[sphere.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    sag = radius - np.abs(np.einsum("fi,fi->f", normals, tri[:, 0])).min()
    assert 0 < sag < 3e-5
    excess = (depths[0] - s)[clear]
    bound = (sag / cos_inc / np.sqrt(A))[clear]  # unit-z rays are sqrt(A) long
    assert excess.min() > -2e-6, excess.min()
    assert (excess <= bound + 2e-6).all(), (excess - bound).max()
    assert excess.max() > 0.2 * sag  # the faceting is visible: the comparison is not vacuous
    assert (ids[0][clear] == 3).all()
    sure_miss = (disc < -1e-3 * np.abs(B * B).max())
    assert (ids[0][sure_miss] == -1).all()
    assert (depths[0][sure_miss] > s[clear].max()).all()  # the floor behind the sphere


def test_background_and_validation(device):
    scene = MeshScene([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], device=device)
    K = intrinsics(8, 6, 10.0)
    depths, ids = render_depth(scene, K[None], look_at([5, 5, 5], [6, 6, 6])[None], [(8, 6)])
    assert (depths[0] == 0).all() and (ids[0] == -1).all()
    with pytest.raises(ValueError, match="Ts_w2c"):
        render_depth(scene, K[None], np.eye(4), [(8, 6)])
    with pytest.raises(ValueError, match="image_sizes"):
        render_depth(scene, K[None], np.eye(4)[None], [(8, 0)])
    with pytest.raises(ValueError, match="faces"):
        MeshScene([[0, 0, 0]], [[0, 1, 2]], device=device)
