"""`sdt6d demo`, run small and in-process: its PLY lies on the scene it rendered, its PNG opens."""
import numpy as np
import pytest

from sdt6d_warp.cli import main
from sdt6d_warp.demo import build_bin_scene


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
