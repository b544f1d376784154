"""Synthetic scenes: determinism, masks consistent with depth, BOP visibility semantics, the
sensor model's effects, and a BOP round trip through the loader."""
import dataclasses

import numpy as np
import pytest

from sdt6d_warp.data.bop import BopDataset
from sdt6d_warp.data.pile import BinSpec
from sdt6d_warp.data.render import MeshScene, raycast_views, render_depth
from sdt6d_warp.data.sensor import SensorModel
from sdt6d_warp.data.synth import CameraRig, SceneGenerator, depth_contact_sheet, write_bop_dataset

RIG = CameraRig(num_cameras=3, image_sizes=((96, 72), (120, 90), (96, 72)))
BIN = BinSpec(inner_size=(0.16, 0.12), height=0.08)
CLEAN = SensorModel(noise_base=0.0, noise_quadratic=0.0, grazing_hard_deg=90.0, grazing_soft_deg=89.9,
                    edge_dropout=0.0, projector_baseline=0.0, depth_scale=0.1)


def _gen(device, sensor=SensorModel(), **kw):
    return SceneGenerator(rig=RIG, bin_spec=BIN, sensor=sensor, num_objects=7, device=device,
                          samples_per_part=512, **kw)


def test_generation_is_deterministic(device):
    g = _gen(device)
    a, b = g.generate(11, 2).sample, g.generate(11, 2).sample
    for x, y in zip(a.depths, b.depths):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.poses_m2w, b.poses_m2w)
    np.testing.assert_array_equal(a.visib_fract, b.visib_fract)
    c = g.generate(11, 3).sample
    assert not np.array_equal(a.poses_m2w, c.poses_m2w)


def test_masks_match_depth_and_visibility(device):
    g = _gen(device, sensor=CLEAN, keep_clean_depth=True)
    scene = g.generate(5, 0)
    s = scene.sample
    lib = g.library.parts
    for i in range(s.num_objects):
        p = lib[scene.pile.class_index[i]]
        T = s.poses_m2w[i]
        alone = MeshScene(p.vertices @ T[:3, :3].T + T[:3, 3], p.faces, device=device)
        depth_alone, _ = render_depth(alone, s.Ks, s.T_w2c, s.image_sizes)
        for c in range(s.num_views):
            mask = s.instance_masks[c] == i
            silhouette = depth_alone[c] > 0
            # visible pixels are pixels of the object, where the scene's first hit is the object itself
            assert np.all(silhouette[mask])
            np.testing.assert_allclose(scene.clean_depths[c][mask], depth_alone[c][mask], atol=1e-5)
            # BOP counts: unoccluded silhouette, visible part, fraction
            assert abs(scene.gt_info["px_count_all"][i, c] - silhouette.sum()) <= max(2, 0.01 * silhouette.sum())
            assert scene.gt_info["px_count_visib"][i, c] == mask.sum()
            if silhouette.sum():
                assert s.visib_fract[i, c] == pytest.approx(mask.sum() / scene.gt_info["px_count_all"][i, c])
            # with a noise-free sensor, measured depth is the clean depth quantised to 0.1 mm
            measured = s.depths[c][mask]
            assert np.all(measured > 0)
            np.testing.assert_allclose(measured, scene.clean_depths[c][mask], atol=0.5e-4 + 1e-6)
            if mask.any():
                ys, xs = np.nonzero(mask)
                assert scene.gt_info["bbox_visib"][i, c].tolist() == [xs.min(), ys.min(), xs.max() - xs.min() + 1,
                                                                       ys.max() - ys.min() + 1]
    assert np.all((s.visib_fract >= 0) & (s.visib_fract <= 1))
    assert (s.visib_fract < 0.9).any()  # the pile occludes itself


def test_sensor_effects(device):
    g_clean = _gen(device, sensor=CLEAN, keep_clean_depth=True)
    clean = g_clean.generate(8, 0)
    noisy_model = dataclasses.replace(CLEAN, noise_base=0.001)
    noisy = _gen(device, sensor=noisy_model).generate(8, 0)
    shadow = _gen(device, sensor=dataclasses.replace(CLEAN, projector_baseline=0.15)).generate(8, 0)
    mesh, _, _ = g_clean._scene_mesh(clean.pile)
    s = clean.sample
    views = raycast_views(mesh, s.Ks, s.T_w2c, s.image_sizes)
    cos = views.split(views.cos_incidence.numpy())
    for c in range(3):
        ref = clean.clean_depths[c]
        valid = ref > 0
        assert np.array_equal(clean.sample.depths[c] > 0, valid)  # clean sensor drops nothing
        # residuals normalised by the model's sigma = 1 mm / sqrt(max(cos, 0.1)) are unit normal
        z = ((noisy.sample.depths[c] - ref) * np.sqrt(np.maximum(cos[c], 0.1)) / 0.001)[valid]
        assert abs(z.mean()) < 0.1 and 0.9 < z.std() < 1.1
        counts = noisy.sample.depths[c][valid] / 1e-4
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)  # quantised to 0.1 mm
        lost = valid & (shadow.sample.depths[c] == 0)
        assert lost.sum() > 0  # a projector 15 cm to the side shadows the pile's edges and the walls
        assert np.array_equal(shadow.sample.depths[c][valid & ~lost], clean.sample.depths[c][valid & ~lost])


def test_bop_round_trip(device, tmp_path):
    g = _gen(device)
    written = write_bop_dataset(g, tmp_path, 2, seed=4)
    assert (tmp_path / "contact_sheet.png").is_file() and (tmp_path / "models" / "models_info.json").is_file()
    ds = BopDataset(tmp_path, split="train")
    assert len(ds) == 2
    for a, b in zip(written, ds):
        assert b.sensors == a.sensors and b.reference_view == 0
        for x, y in zip(a.depths, b.depths):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(a.instance_masks, b.instance_masks):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_allclose(b.poses_m2w, a.poses_m2w, atol=1e-12)
        np.testing.assert_allclose(b.T_w2c, a.T_w2c, atol=1e-12)
        np.testing.assert_allclose(b.Ks, a.Ks, atol=1e-12)
        np.testing.assert_array_equal(b.obj_ids, a.obj_ids)
        np.testing.assert_array_equal(b.visib_fract, a.visib_fract)
    V, F = ds.model(written[0].obj_ids[0])
    part = g.library.by_id[int(written[0].obj_ids[0])]
    np.testing.assert_allclose(V, part.vertices, atol=1e-7)  # float32 mm in the PLY
    assert depth_contact_sheet(written).shape[2] == 3
