"""MV-YCB SymMovCam reader on hand-written files: Blender YAML poses, 1/65536 m depth with the
ray-angle correction, class names, segmentation masks."""
import numpy as np
import pytest
from PIL import Image

yaml = pytest.importorskip("yaml")  # PyYAML reads the SymMovCam pose files

from sdt6d_warp.data.mvycb import BLENDER_TO_OPENCV, MvYcbDataset, MvYcbFormatError, symmovcam_intrinsics


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


W, H = 48, 36
CAMS = [_T(_rot([1, 0, 0], 2.8), [0.01, 0.02, 0.7]), _T(_rot([1, 1, 0], 2.5), [-0.03, 0.0, 0.8])]  # world->camera (OpenCV)
OBJECTS = {"master_chef_can.001": (1, _T(_rot([0, 0, 1], 0.3), [0.05, 0.0, 0.02])),
           "bowl.002": (3, _T(_rot([0, 1, 0], 0.7), [-0.04, 0.03, 0.01]))}


def write_symmovcam(root, z=0.6):
    seq = root / "data" / "sequence000000007"
    for sub in ("depth", "segment", "poses"):
        (seq / sub).mkdir(parents=True)
    (root / "image_sets").mkdir()
    (root / "image_sets" / "val.txt").write_text("sequence000000007/TYPE0050\nsequence000000007/TYPE0051\n")
    (root / "dataset_config").mkdir()
    (root / "dataset_config" / "classes_with_numbers.txt").write_text("002_master_chef_can\n003_cracker_box\n024_bowl\n")
    K = symmovcam_intrinsics()
    v, u = np.mgrid[:H, :W]
    cos = np.cos(np.arctan(np.hypot(u - K[0, 2], v - K[1, 2]) / K[0, 0]))
    for f, T_w2c in zip((50, 51), CAMS):
        # the stored value is z * cos(ray angle) in units of 1/65536 m
        Image.fromarray(np.round(z * cos * 65536).astype(np.uint16)).save(seq / "depth" / f"depth{f:04d}.png")
        seg = np.zeros((H, W), np.uint8)
        seg[:10, :10] = 1
        seg[20:, 30:] = 3
        Image.fromarray(seg).save(seq / "segment" / f"segment{f:04d}.png")
        cam = (np.linalg.inv(T_w2c) @ BLENDER_TO_OPENCV).tolist()  # Blender camera->world
        poses = {"cam": cam}
        for name, (_, M) in OBJECTS.items():
            m2c = T_w2c @ M
            stored = m2c.copy()
            stored[1, :] *= -1
            poses[name] = {"matrix": stored.tolist(), "in_frame": not (f == 51 and name == "bowl.002")}
        (seq / "poses" / f"pose{f:04d}.yaml").write_text(yaml.safe_dump(poses))
    return seq


def test_symmovcam_sample(tmp_path):
    write_symmovcam(tmp_path)
    ds = MvYcbDataset(tmp_path, split="val", frames=(50, 51))
    assert len(ds) == 1
    s = ds[0]
    assert s.scene_id == 7 and s.image_ids == [50, 51] and s.num_views == 2
    np.testing.assert_allclose(s.depths[0], 0.6, atol=1.0 / 65536 / 0.99)
    for c in range(2):
        np.testing.assert_allclose(s.T_w2c[c], CAMS[c], atol=1e-12)
    names = sorted(OBJECTS)  # bowl.002, master_chef_can.001
    np.testing.assert_array_equal(s.obj_ids, [OBJECTS[n][0] for n in names])
    for i, n in enumerate(names):
        np.testing.assert_allclose(s.poses_m2w[i], OBJECTS[n][1], atol=1e-12)
    assert s.visib_fract[0, 1] == 0.0 and np.isnan(s.visib_fract[0, 0])
    assert (s.instance_masks[0][:10, :10] == 1).all() and (s.instance_masks[0][20:, 30:] == 0).all()
    assert (s.instance_masks[0] == -1).sum() == W * H - 100 - 16 * 18


def test_symmovcam_errors(tmp_path):
    seq = write_symmovcam(tmp_path)
    (seq / "poses" / "pose0051.yaml").write_text("cam: [1, 2\n")
    with pytest.raises(MvYcbFormatError, match=r"pose0051\.yaml: malformed YAML"):
        MvYcbDataset(tmp_path, frames=(50, 51))[0]
    (seq / "depth" / "depth0050.png").unlink()
    with pytest.raises(MvYcbFormatError, match=r"depth0050\.png: image not found"):
        MvYcbDataset(tmp_path, frames=(50,))[0]
    with pytest.raises(MvYcbFormatError, match=r"train\.txt: file not found"):
        MvYcbDataset(tmp_path, split="train")
