"""MV-YCB SymMovCam reader on hand-written files: Blender YAML poses, 1/65536 m depth with the
ray-angle correction, class names, segmentation masks.

The fixture is written from first principles, not with the reader's constants: cameras are
placed by position and look-at target, their Blender camera->world matrix is built from the
Blender camera axes (x right, y up, z backwards: the camera looks along -z), and the expected
OpenCV world->camera from the OpenCV axes (x right, y down, z forwards)."""
import numpy as np
import pytest
from PIL import Image

yaml = pytest.importorskip("yaml")  # PyYAML reads the SymMovCam pose files

from sdt6d_warp.data.mvycb import MvYcbDataset, MvYcbFormatError, symmovcam_intrinsics  # noqa: E402


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _camera_axes(position, target, world_up=(0.0, 0.0, 1.0)):
    """(right, up, forward) unit vectors in the world of a camera at `position` looking at
    `target` with no roll."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, world_up)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward), forward


def blender_cam_to_world(position, target):
    """Blender's camera->world: columns are the camera's x (right), y (up), z (backwards) axes."""
    right, up, forward = _camera_axes(position, target)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, up, -forward, position
    return T


def opencv_world_to_cam(position, target):
    """OpenCV's world->camera: rows are the camera's x (right), y (down), z (forwards) axes."""
    right, up, forward = _camera_axes(position, target)
    R = np.stack([right, -up, forward])
    return _T(R, -R @ np.asarray(position, float))


W, H = 48, 36
CAMERAS = [((0.05, -0.6, 0.45), (0.0, 0.0, 0.02)), ((-0.5, 0.2, 0.55), (0.01, -0.02, 0.0))]  # (position, target) m
OBJECTS = {"master_chef_can.001": (1, _T(_rot([0, 0, 1], 0.3), [0.05, 0.0, 0.02])),  # model->world
           "bowl.002": (3, _T(_rot([0, 1, 0], 0.7), [-0.04, 0.03, 0.01]))}


def stored_object_matrix(m2c_opencv):
    """An object's 'matrix' as the SymMovCam files hold it: the model->camera pose in a camera
    frame with y up and z forwards (SyMFM6D's loader negates row 1 to get OpenCV's y down).
    That frame is left-handed, so the stored rotation has det -1."""
    stored = m2c_opencv.copy()
    stored[1, :] *= -1.0
    return stored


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
    for f, (position, target) in zip((50, 51), CAMERAS):
        # the stored value is z * cos(ray angle) in units of 1/65536 m
        Image.fromarray(np.round(z * cos * 65536).astype(np.uint16)).save(seq / "depth" / f"depth{f:04d}.png")
        seg = np.zeros((H, W), np.uint8)
        seg[:10, :10] = 1
        seg[20:, 30:] = 3
        Image.fromarray(seg).save(seq / "segment" / f"segment{f:04d}.png")
        cam = blender_cam_to_world(position, target)
        assert np.linalg.det(cam[:3, :3]) == pytest.approx(1.0)
        poses = {"cam": cam.tolist()}
        for name, (_, M) in OBJECTS.items():
            stored = stored_object_matrix(opencv_world_to_cam(position, target) @ M)
            assert np.linalg.det(stored[:3, :3]) == pytest.approx(-1.0)
            poses[name] = {"matrix": stored.tolist(), "in_frame": not (f == 51 and name == "bowl.002")}
        (seq / "poses" / f"pose{f:04d}.yaml").write_text(yaml.safe_dump(poses))
    return seq


def test_fixture_rotations_are_proper():
    # the first-principles cameras and poses are rotations (det +1), and the two camera
    # conventions describe the same camera: the OpenCV camera->world is Blender's with y, z flipped
    for position, target in CAMERAS:
        blender, opencv = blender_cam_to_world(position, target), opencv_world_to_cam(position, target)
        for R in (blender[:3, :3], opencv[:3, :3]):
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
        c2w = np.linalg.inv(opencv)
        np.testing.assert_allclose(c2w[:3, 0], blender[:3, 0], atol=1e-12)
        np.testing.assert_allclose(c2w[:3, 1:3], -blender[:3, 1:3], atol=1e-12)
        # the target lies on the optical axis, in front of the OpenCV camera
        p = opencv @ np.r_[target, 1.0]
        assert p[2] > 0 and abs(p[0]) < 1e-12 and abs(p[1]) < 1e-12
    for _, M in OBJECTS.values():
        assert np.linalg.det(M[:3, :3]) == pytest.approx(1.0)


def test_symmovcam_sample(tmp_path):
    write_symmovcam(tmp_path)
    ds = MvYcbDataset(tmp_path, split="val", frames=(50, 51))
    assert len(ds) == 1
    s = ds[0]
    assert s.scene_id == 7 and s.image_ids == [50, 51] and s.num_views == 2
    np.testing.assert_allclose(s.depths[0], 0.6, atol=1.0 / 65536 / 0.99)
    for c, (position, target) in enumerate(CAMERAS):
        np.testing.assert_allclose(s.T_w2c[c], opencv_world_to_cam(position, target), atol=1e-12)
        assert np.linalg.det(s.T_w2c[c][:3, :3]) == pytest.approx(1.0)
    names = sorted(OBJECTS)  # bowl.002, master_chef_can.001
    np.testing.assert_array_equal(s.obj_ids, [OBJECTS[n][0] for n in names])
    for i, n in enumerate(names):
        np.testing.assert_allclose(s.poses_m2w[i], OBJECTS[n][1], atol=1e-12)
        assert np.linalg.det(s.poses_m2w[i][:3, :3]) == pytest.approx(1.0)
    assert s.visib_fract[0, 1] == 0.0 and np.isnan(s.visib_fract[0, 0])
    assert (s.instance_masks[0][:10, :10] == 1).all() and (s.instance_masks[0][20:, 30:] == 0).all()
    assert (s.instance_masks[0] == -1).sum() == W * H - 100 - 16 * 18


def test_symmovcam_errors(tmp_path):
    seq = write_symmovcam(tmp_path)
    # an object matrix that is a proper rotation is not in the files' left-handed camera frame:
    # after the row flip it is a reflection, refused by the one rigid-transform check
    good = (seq / "poses" / "pose0050.yaml").read_text()
    poses = yaml.safe_load(good)
    poses["bowl.002"]["matrix"] = np.eye(4).tolist()
    (seq / "poses" / "pose0050.yaml").write_text(yaml.safe_dump(poses))
    with pytest.raises(MvYcbFormatError, match=r"pose0050\.yaml 'bowl\.002' \(after the SymMovCam axis convention\) "
                                               r"must be a rigid transform .*det R = -1"):
        MvYcbDataset(tmp_path, frames=(50, 51))[0]
    (seq / "poses" / "pose0050.yaml").write_text(good)
    (seq / "poses" / "pose0051.yaml").write_text("cam: [1, 2\n")
    with pytest.raises(MvYcbFormatError, match=r"pose0051\.yaml: malformed YAML"):
        MvYcbDataset(tmp_path, frames=(50, 51))[0]
    (seq / "depth" / "depth0050.png").unlink()
    with pytest.raises(MvYcbFormatError, match=r"depth0050\.png: image not found"):
        MvYcbDataset(tmp_path, frames=(50,))[0]
    with pytest.raises(MvYcbFormatError, match=r"train\.txt: file not found"):
        MvYcbDataset(tmp_path, split="train")
