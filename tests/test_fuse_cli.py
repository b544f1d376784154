"""`sdt6d fuse` on a small written synthetic dataset: its PLY and NPZ hold what SparseTSDF and
fuse_point_cloud give when run directly on the group's files (read here from the BOP files
themselves, not through the loader), phi lies in [-1, 1], and mistakes exit 2 with one line."""
import json

import numpy as np
import pytest

from sdt6d_warp.commands import main

VOXEL = 0.004


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset

    root = tmp_path_factory.mktemp("fuse") / "ds"
    gen = SceneGenerator(library=PartLibrary(["hex_nut", "spur_gear"]),
                         rig=CameraRig(num_cameras=3, image_sizes=((160, 128),)), num_objects=3)
    write_bop_dataset(gen, root, 2, seed=11, split="test", contact_sheet=False)
    return root


def group_views(root, scene: int):
    """Depth (metres), K and T_w2c of every camera of image 0 of `scene`, from the BOP files."""
    from PIL import Image

    folder = root / "test" / f"{scene:06d}"
    depths, Ks, Ts = [], [], []
    for cam_file in sorted(folder.glob("scene_camera_*.json")):
        sensor = cam_file.stem[len("scene_camera_"):]
        cam = json.loads(cam_file.read_text())["0"]
        raw = np.asarray(Image.open(folder / f"depth_{sensor}" / "000000.png"), dtype=np.float64)
        depths.append((raw * cam["depth_scale"] / 1000.0).astype(np.float32))  # BOP: depth_scale mm per unit
        Ks.append(np.reshape(cam["cam_K"], (3, 3)))
        T = np.eye(4)
        T[:3, :3] = np.reshape(cam["cam_R_w2c"], (3, 3))
        T[:3, 3] = np.asarray(cam["cam_t_w2c"]) / 1000.0
        Ts.append(T)
    return depths, np.array(Ks), np.array(Ts)


def read_output(path):
    """(points (M, 3), phi (M,) or None) of a PLY or NPZ the command wrote."""
    if path.suffix == ".npz":
        with np.load(path) as z:
            return z["points"], (z["phi"] if "phi" in z else None)
    trimesh = pytest.importorskip("trimesh")
    cloud = trimesh.load(path)
    raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    return np.asarray(cloud.vertices), (np.asarray(raw["phi"]) if "phi" in raw.dtype.names else None)


def sorted_rows(a):
    a = np.asarray(a, np.float64)
    return a[np.lexsort(a.T[::-1])]


@pytest.mark.parametrize("suffix", [".ply", ".npz"])
@pytest.mark.parametrize("representation", ["tsdf", "pc"])
def test_fuse_matches_a_direct_fusion(dataset, tmp_path, device, representation, suffix, capsys):
    from sdt6d_warp.tsdf import SparseTSDF, fuse_point_cloud

    out = tmp_path / f"scene1{suffix}"
    rc = main(["fuse", "--dataset", str(dataset), "--scene", "1", "--out", str(out), f"--{representation}",
               "--voxel-size", str(VOXEL), "--device", device])
    assert rc == 0
    assert "3 views" in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    points, phi = read_output(out)

    depths, Ks, Ts = group_views(dataset, 1)
    if representation == "tsdf":
        volume = SparseTSDF(VOXEL, device=device)
        volume.integrate_views(depths, Ks, Ts, depth_scale=1.0, depth_max=3.0)
        want = np.asarray(volume.to_points_sdf())
        assert phi is not None and len(phi) == len(points)
        assert phi.min() >= -1.0 and phi.max() <= 1.0 and (phi < 0).any() and (phi > 0).any()
        got = np.concatenate([points, phi[:, None]], axis=1)
    else:
        want = np.asarray(fuse_point_cloud(depths, Ks, Ts, depth_scale=1.0, voxel_size=VOXEL, device=device))
        assert phi is None
        got = points
    assert len(got) == len(want) > 1000
    # the same voxels (CUDA lists them in another order); PC voxel means may sum in another order
    np.testing.assert_allclose(sorted_rows(got), sorted_rows(want), atol=2e-6)


def test_fuse_groups_follow_the_dataset(dataset, tmp_path):
    a, b = tmp_path / "s0.npz", tmp_path / "s1.npz"
    for scene, path in ((0, a), (1, b)):
        assert main(["fuse", "--dataset", str(dataset), "--scene", str(scene), "--out", str(path),
                     "--voxel-size", str(VOXEL)]) == 0
    with np.load(a) as za, np.load(b) as zb:
        assert str(za["representation"]) == "tsdf" and float(za["voxel_size"]) == VOXEL
        assert int(za["scene_id"]) == 0 and int(zb["scene_id"]) == 1
        assert len(za["points"]) != len(zb["points"]) or not np.array_equal(za["points"], zb["points"])


@pytest.mark.parametrize("change, message", [
    ({"--dataset": "missing"}, "no such folder"),
    ({"--scene": "7"}, "no such scene"),
    ({"--group": "3"}, "multi-view group"),
    ({"--out": "fused.txt"}, ".ply or .npz"),
    ({"--voxel-size": "-0.002"}, "positive"),
])
def test_fuse_mistakes_exit_2_in_one_line(dataset, tmp_path, capsys, change, message):
    args = {"--dataset": str(dataset), "--scene": "0", "--out": "fused.ply", "--voxel-size": "0.004"}
    args.update(change)
    if args["--dataset"] == "missing":
        args["--dataset"] = str(tmp_path / "missing")
    args["--out"] = str(tmp_path / args["--out"])
    rc = main(["fuse", *[x for kv in args.items() for x in kv]])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sdt6d fuse: ") and message in err[0]
    assert not list(tmp_path.glob("fused*"))
