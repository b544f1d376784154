"""`sdt6d demo`, run small and in-process: its PLY lies on the scene it rendered, its PNG opens."""
import numpy as np
import pytest

from sdt6d_warp.cli import main
from sdt6d_warp.data.bin_scene import build_bin_scene


def test_demo_writes_a_surface_on_the_scene(tmp_path, device, capsys):
    trimesh = pytest.importorskip("trimesh")
    from PIL import Image
    from scipy.spatial import cKDTree

    out = tmp_path / "demo"
    voxel = 0.004
    rc = main(["demo", "--out", str(out), "--device", device, "--views", "3", "--width", "192",
               "--height", "160", "--voxel-size", str(voxel), "--objects", "4", "--seed", "3"])
    assert rc == 0
    printed = capsys.readouterr().out
    for step in ("ray-cast depth", "TSDF fusion", "surface extraction", "total"):
        assert step in printed
    assert not list(out.glob(".*"))  # no temp files left behind

    cloud = trimesh.load(out / "fused.ply")
    points = np.asarray(cloud.vertices)
    assert len(points) > 2000
    normals = np.stack([cloud.metadata["_ply_raw"]["vertex"]["data"][k] for k in ("nx", "ny", "nz")], 1)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)

    scene = build_bin_scene(3, 4)
    mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    samples, _ = trimesh.sample.sample_surface_even(mesh, 300_000, seed=0)
    dist, _ = cKDTree(samples).query(points)
    # the sample spacing (about 1 mm) adds to the true distance
    assert np.median(dist) < 0.25 * voxel
    assert (dist < voxel).mean() > 0.98

    with Image.open(out / "demo.png") as im:
        assert im.width >= 1000 and im.height >= 400
        rgb = np.asarray(im.convert("RGB"))
    right = rgb[:, rgb.shape[1] // 2:]
    assert (right.std(axis=2) > 10).mean() > 0.05  # the surface rendering is there, in colour


def test_scene_builders_live_in_the_data_package():
    # the benchmarks and tests take the bin scene and cameras from sdt6d_warp.data.bin_scene,
    # never from the demo command
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    for path in [*root.glob("benchmarks/*.py"), *root.glob("tests/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert node.module != "sdt6d_warp.demo", f"{path.name} imports from sdt6d_warp.demo"
            elif isinstance(node, ast.Import):
                assert all(a.name != "sdt6d_warp.demo" for a in node.names), f"{path.name} imports sdt6d_warp.demo"


def test_ring_cameras_look_at_the_bin():
    from sdt6d_warp.data.bin_scene import ring_cameras

    Ks, Ts = ring_cameras(5, 320, 240)
    target = np.array([0.0, 0.0, 0.03, 1.0])  # a point above the bin's floor centre
    for K, T in zip(Ks, Ts):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        p = T @ target
        uv = (K @ p[:3])[:2] / p[2]
        assert p[2] > 0
        np.testing.assert_allclose(uv, [(320 - 1) / 2, (240 - 1) / 2], atol=1e-9)  # on the optical axis
