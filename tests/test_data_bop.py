"""BOP loader on hand-written IPD-style files: sensor suffixes, depth_scale 0.1 and 1.0, image
sizes differing per sensor, GT lists in different orders, grouping, and the error messages."""
import json
import re

import numpy as np
import pytest
from PIL import Image

from sdt6d_warp.data.bop import BopDataset, BopFormatError, default_reference_sensor
from sdt6d_warp.data.sample import depth_from_bop, depth_to_bop, mm_to_m, pose_from_bop, pose_to_bop


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _T(R, t_mm):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t_mm
    return T  # in mm: the files' units, built by hand here


SENSORS = {"photoneo": dict(size=(40, 30), scale=0.1), "cam1": dict(size=(64, 48), scale=1.0)}
W2C_MM = {"photoneo": _T(_rot([1, 0, 0], np.pi), [10.0, -20.0, 900.0]),
          "cam1": _T(_rot([1, 0.2, 0], 2.5), [-50.0, 30.0, 800.0]),
          "cam2": _T(_rot([0.3, 1, 0], 2.8), [60.0, 10.0, 850.0]),
          "cam3": _T(_rot([1, -0.4, 0.1], 2.7), [5.0, 70.0, 780.0])}
# all four of IPD's sensor names (cam1 sorts before photoneo)
IPD_SENSORS = {**SENSORS, "cam2": dict(size=(48, 36), scale=1.0), "cam3": dict(size=(32, 24), scale=1.0)}
M2W_MM = [(4, _T(_rot([0, 0, 1], 0.4), [12.0, -8.0, 30.0])), (18, _T(_rot([1, 1, 0], 1.1), [-40.0, 25.0, 5.0]))]


def write_ipd_style(root, targets=None, drop=None, sensors=SENSORS):
    scene = root / "test" / "000003"
    for s, spec in sensors.items():
        (scene / f"depth_{s}").mkdir(parents=True, exist_ok=True)
        (scene / f"mask_visib_{s}").mkdir(parents=True, exist_ok=True)
        w, h = spec["size"]
        K = [500.0, 0, (w - 1) / 2, 0, 510.0, (h - 1) / 2, 0, 0, 1]
        T = W2C_MM[s]
        cams, gts, infos = {}, {}, {}
        for im in (0, 1):
            cams[str(im)] = {"cam_K": K, "cam_R_w2c": T[:3, :3].reshape(-1).tolist(), "cam_t_w2c": T[:3, 3].tolist(),
                             "depth_scale": spec["scale"]}
            order = [0, 1] if s == "photoneo" else [1, 0]  # cam1 lists the objects the other way round
            gts[str(im)] = []
            infos[str(im)] = []
            for j, i in enumerate(order):
                oid, M = M2W_MM[i]
                m2c = T @ M
                gts[str(im)].append({"obj_id": oid, "cam_R_m2c": m2c[:3, :3].reshape(-1).tolist(), "cam_t_m2c": m2c[:3, 3].tolist()})
                infos[str(im)].append({"visib_fract": 0.25 + 0.5 * i + (0.1 if s == "cam1" else 0.0)})
                mask = np.zeros((h, w), np.uint8)
                mask[2 + 10 * i: 8 + 10 * i, 3:9] = 255
                Image.fromarray(mask).save(scene / f"mask_visib_{s}" / f"{im:06d}_{j:06d}.png")
            raw = (np.arange(w * h).reshape(h, w) % 1000 + 5000 + im).astype(np.uint16)
            Image.fromarray(raw).save(scene / f"depth_{s}" / f"{im:06d}.png")
        for name, obj in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
            (scene / f"{name}_{s}.json").write_text(json.dumps(obj))
        (root / f"camera_{s}.json").write_text(json.dumps({"width": w, "height": h, "depth_scale": spec["scale"]}))
    (root / "models").mkdir(exist_ok=True)
    (root / "models" / "models_info.json").write_text(json.dumps({
        "4": {"diameter": 30.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
        "18": {"diameter": 50.0, "symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()]}}))
    if targets is not None:
        (root / "test_targets_multiview_bop25.json").write_text(json.dumps(targets))
    return scene


def test_unit_conversions():
    T = pose_from_bop(np.eye(3).reshape(-1), [1000.0, -250.0, 2.0])
    np.testing.assert_allclose(T[:3, 3], [1.0, -0.25, 0.002])
    R, t = pose_to_bop(T)
    np.testing.assert_allclose(t, [1000.0, -250.0, 2.0])
    raw = np.array([[0, 1, 65535]], np.uint16)
    np.testing.assert_allclose(depth_from_bop(raw, 0.1), [[0.0, 1e-4, 6.5535]], rtol=1e-7)
    np.testing.assert_array_equal(depth_to_bop(depth_from_bop(raw, 0.1), 0.1), raw)
    with pytest.raises(ValueError, match="does not fit"):
        depth_to_bop(np.array([[7.0]], np.float32), 0.1)
    assert mm_to_m(25.0) == 0.025


def test_ipd_style_scene(tmp_path):
    write_ipd_style(tmp_path)
    ds = BopDataset(tmp_path, split="test", reference_sensor="photoneo")
    assert len(ds) == 2  # same im_id across sensors
    s = ds[1]
    assert s.sensors == ["cam1", "photoneo"] and s.reference_view == 1 and s.image_ids == [1, 1]
    assert [d.shape for d in s.depths] == [(48, 64), (30, 40)]
    # depth: raw counts x depth_scale mm -> metres; photoneo 0.1 mm per count, cam1 1 mm
    assert s.depths[1][0, 0] == pytest.approx(5001 * 0.1 / 1000, rel=1e-6)
    assert s.depths[0][0, 1] == pytest.approx(5002 * 1.0 / 1000, rel=1e-6)
    for c, name in enumerate(s.sensors):
        np.testing.assert_allclose(s.T_w2c[c][:3, 3], W2C_MM[name][:3, 3] / 1000, atol=1e-12)
    np.testing.assert_array_equal(s.obj_ids, [4, 18])
    for i, (oid, M) in enumerate(M2W_MM):
        np.testing.assert_allclose(s.poses_m2w[i][:3, :3], M[:3, :3], atol=1e-12)
        np.testing.assert_allclose(s.poses_m2w[i][:3, 3], M[:3, 3] / 1000, atol=1e-12)
    # cam1 lists the objects in the other order: matched by obj_id and position
    np.testing.assert_allclose(s.visib_fract, [[0.35, 0.25], [0.85, 0.75]])
    assert (s.instance_masks[1][2:8, 3:9] == 0).all() and (s.instance_masks[1][12:18, 3:9] == 1).all()
    assert (s.instance_masks[0][2:8, 3:9] == 0).all()  # cam1's mask file 000001 is object 0
    assert (s.instance_masks[1] >= 0).sum() == 72
    np.testing.assert_allclose(s.poses_m2c()[0][:3, 3], (W2C_MM["photoneo"] @ M2W_MM[0][1])[:3, 3] / 1000, atol=1e-12)
    syms = ds.symmetries(4)
    assert len(syms) == 315 and len(ds.symmetries(18)) == 2


def test_grouping_from_targets_and_custom(tmp_path):
    write_ipd_style(tmp_path, targets=[{"scene_id": 3, "im_id": 1, "obj_id": 4, "inst_count": 1},
                                       {"scene_id": 3, "im_id": 1, "obj_id": 18, "inst_count": 1},
                                       {"scene_id": 3, "im_id": [["photoneo", 0], ["cam1", 1]]}])
    ds = BopDataset(tmp_path, reference_sensor="photoneo")
    assert ds.groups == [(3, [("cam1", 1), ("photoneo", 1)]), (3, [("photoneo", 0), ("cam1", 1)])]
    assert ds[1].image_ids == [0, 1] and ds[1].reference_view == 0
    pairs = BopDataset(tmp_path, grouping=2, sensors=["photoneo"])
    assert pairs.groups == [(3, [("photoneo", 0), ("photoneo", 1)])]
    custom = BopDataset(tmp_path, grouping=lambda sid, ims: [[("cam1", i) for i in ims["cam1"]]])
    assert custom[0].sensors == ["cam1", "cam1"]


def test_errors_name_the_file(tmp_path):
    scene = write_ipd_style(tmp_path)
    ds = BopDataset(tmp_path)
    with pytest.raises(BopFormatError, match=r"none/test: split folder not found"):
        bad = tmp_path / "none"
        bad.mkdir()
        BopDataset(bad)
    (scene / "depth_cam1" / "000000.png").unlink()
    with pytest.raises(BopFormatError, match=r"depth_cam1.*000000\.png: depth image not found"):
        ds[0]
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(scene / "depth_cam1" / "000000.png")
    with pytest.raises(BopFormatError, match=r"000000\.png: expected a single-channel 16-bit"):
        ds[0]
    Image.fromarray(np.zeros((40, 64), np.uint16)).save(scene / "depth_cam1" / "000000.png")
    with pytest.raises(BopFormatError, match=r"000000\.png: depth is 64x40, expected 64x48"):
        ds[0]
    cams = json.loads((scene / "scene_camera_photoneo.json").read_text())
    del cams["1"]["cam_R_w2c"]
    (scene / "scene_camera_photoneo.json").write_text(json.dumps(cams))
    with pytest.raises(BopFormatError, match=r"scene_camera_photoneo\.json \[1\]: missing cam_R_w2c"):
        BopDataset(tmp_path)[1]
    (scene / "scene_gt_photoneo.json").write_text("{not json")
    with pytest.raises(BopFormatError, match=r"scene_gt_photoneo\.json: malformed JSON"):
        BopDataset(tmp_path)[1]
    with pytest.raises(BopFormatError, match="split folder not found"):
        BopDataset(tmp_path, split="val")


@pytest.mark.parametrize("scale", [float("nan"), float("inf"), 0, -1.0, "0.1", True, None])
def test_a_depth_scale_that_is_no_positive_number_names_the_file_and_image(tmp_path, scale):
    # such a scale would empty the view (or fill it with NaN) while the sample still counts it
    scene = write_ipd_style(tmp_path)
    path = scene / "scene_camera_cam1.json"
    cams = json.loads(path.read_text())
    cams["1"]["depth_scale"] = scale
    path.write_text(json.dumps(cams))  # json writes NaN and Infinity, as a careless exporter does
    ds = BopDataset(tmp_path)
    assert ds[0].meta["depth_scale"] == [1.0, 0.1]  # image 0 keeps its scales (cam1, photoneo)
    with pytest.raises(BopFormatError, match=r"scene_camera_cam1\.json image 1: depth_scale must be a positive "
                                             r"finite number .*got " + re.escape(repr(scale))):
        ds[1]


def test_ipd_reference_defaults_to_the_toolkits_eval_sensor(tmp_path):
    # bop_toolkit scores IPD in the photoneo frame (dataset_params: eval_sensor 'photoneo'),
    # although cam1, cam2, cam3 sort before it; the folder is not named 'ipd' here, so the
    # dataset is known by its sensor names
    write_ipd_style(tmp_path, sensors=IPD_SENSORS)
    s = BopDataset(tmp_path)[0]
    assert s.sensors == ["cam1", "cam2", "cam3", "photoneo"] and s.reference_view == 3
    for i, (_, M) in enumerate(M2W_MM):
        want = W2C_MM["photoneo"] @ M
        np.testing.assert_allclose(s.poses_m2c()[i][:3, :3], want[:3, :3], atol=1e-12)
        np.testing.assert_allclose(s.poses_m2c()[i][:3, 3], want[:3, 3] / 1000, atol=1e-12)
    # reference_sensor= still overrides
    other = BopDataset(tmp_path, reference_sensor="cam2")[0]
    assert other.reference_view == 1
    for oid, M in M2W_MM:  # GT in cam2's list order (the fixture reverses it for the cams)
        i = list(other.obj_ids).index(oid)
        np.testing.assert_allclose(other.poses_m2c()[i][:3, 3], (W2C_MM["cam2"] @ M)[:3, 3] / 1000, atol=1e-12)
    # scoring opens the same reference
    from sdt6d_warp.metrics.bop_eval import open_for_scoring
    assert open_for_scoring(tmp_path).reference_sensor == "photoneo"


def test_default_reference_sensor_by_folder_and_sensor_names():
    # the toolkit's eval sensors: ipd -> photoneo, xyzibd -> xyz, itoddmv -> 3dlong
    assert default_reference_sensor(["cam1", "cam2", "cam3", "photoneo"]) == "photoneo"
    assert default_reference_sensor(["photoneo", "realsense", "xyz"]) == "xyz"
    assert default_reference_sensor(["cam0", "cam1", "cam2", "3dlong"]) == "3dlong"
    assert default_reference_sensor(["photoneo", "xyz"], "xyzibd") == "xyz"
    assert default_reference_sensor(["3dlong", "cam1"], "itodd_mv") == "3dlong"
    # a sensor no known dataset has, or an unknown dataset: the first sorted
    assert default_reference_sensor(["cam1", "photoneo", "zed"]) == "cam1"
    assert default_reference_sensor(["b", "a"], "mydata") == "a"
    assert default_reference_sensor([""]) == ""
    with pytest.raises(ValueError, match="sensors"):
        default_reference_sensor([])
