"""Training input = inference input under world-rotation augmentation (issue 19 item 1).

The training batch of a scene rotated by the augmentation A must be what inference computes from
the same cameras placed in the rotated world: the same voxels, the same features, GT poses A T.
The reference places the cameras by composing their camera->world poses with A (c2w' = A c2w) and
fuses them with SceneFuser, the inference path, then compares with Batcher's training batch.
"""
from dataclasses import replace

import numpy as np
import pytest
import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import ModelConfig
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.train.config import DataConfig
from sdt6d_warp.train.data import Batcher, TrainScene

VOXEL = 0.004


@pytest.fixture(scope="module")
def scene():
    lib = PartLibrary(["hex_nut", "angle_bracket"])
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=2, image_sizes=((192, 160),)), num_objects=(3, 3))
    sample = gen.generate(seed=21, scene_index=0).sample
    class_of = {p.obj_id: c for c, p in enumerate(lib.parts)}
    classes = np.array([class_of[int(o)] for o in sample.obj_ids], dtype=np.int64)
    return TrainScene(sample, classes, "augment-test-0")


def sorted_voxels(x):
    """(coords (N, 4) int64, features (N, C)) in lexicographic order of (batch, x, y, z) in world
    grid units (the per-scene origin added back, so two tensors with other origins compare)."""
    origin = torch.as_tensor(np.asarray(x.origin), dtype=torch.float64).reshape(-1, 3)
    grid = x.indices[:, 1:].double().cpu() + (origin[x.indices[:, 0].long().cpu()] / x.voxel_size).round()
    coords = torch.cat([x.indices[:, :1].cpu().double(), grid], 1).long()
    key = coords[:, 0] * (1 << 60) + (coords[:, 1] + (1 << 19)) * (1 << 40) + (coords[:, 2] + (1 << 19)) * (1 << 20) \
        + coords[:, 3] + (1 << 19)
    order = torch.argsort(key)
    return coords[order], x.features.detach().cpu()[order]


@pytest.mark.parametrize("representation,features", [("tsdf", "phi"), ("tsdf", "phi_weight"), ("pc", "phi")])
def test_training_batch_equals_the_inference_input_of_the_rotated_world(scene, representation, features, device):
    model_cfg = ModelConfig(representation=representation, voxel_size=VOXEL, tsdf_features=features)
    data_cfg = DataConfig(rotate_z=True, tilt_deg=8.0, view_dropout=0.0, depth_noise=0.0)
    batch = Batcher(model_cfg, data_cfg, device, seed=5)([scene], epoch=2, train=True)
    A = batch.transforms[0]
    assert not np.allclose(A, np.eye(4)), "the augmentation drew no rotation"

    sample = scene.sample
    cam_to_world = np.linalg.inv(sample.T_w2c)
    moved = replace(sample, T_w2c=np.stack([np.linalg.inv(A @ c2w) for c2w in cam_to_world]))
    reference = batch_scenes([SceneFuser(representation, VOXEL, device).fuse_sample(moved)], model_cfg)

    assert batch.x.features.shape[1] == model_cfg.in_channels
    got_coords, got_features = sorted_voxels(batch.x)
    ref_coords, ref_features = sorted_voxels(reference)
    if representation == "tsdf":
        # the same fusion in the same world: identical voxel sets, features to float tolerance
        assert torch.equal(got_coords, ref_coords)
        torch.testing.assert_close(got_features, ref_features, atol=1e-5, rtol=0)
    else:
        # rotating back-projected points equals back-projecting in the rotated world up to float
        # rounding, which may move a point that lies on a voxel face into the neighbour
        same = len(set(map(tuple, got_coords.tolist())) ^ set(map(tuple, ref_coords.tolist())))
        assert same <= 0.001 * len(ref_coords), f"{same} of {len(ref_coords)} voxels differ"
    np.testing.assert_allclose(batch.poses[0], A @ sample.poses_m2w, atol=1e-12)


def test_tsdf_offsets_are_gone_and_features_are_phi_and_weight(scene, device):
    """A TSDF voxel is one point on the network's grid: features are phi (in [-1, 1]) and, for
    phi_weight, log(1 + weight) with weight the number of views that observed it (1 or 2 here)."""
    cfg = ModelConfig(representation="tsdf", voxel_size=VOXEL, tsdf_features="phi_weight")
    fused = SceneFuser("tsdf", VOXEL, device).fuse_sample(scene.sample)
    x = batch_scenes([fused], cfg)
    assert len(x.features) == len(fused.points)  # nothing merged
    phi, logw = x.features[:, 0], x.features[:, 1]
    assert float(phi.abs().max()) <= 1.0 + 1e-6
    weights = torch.expm1(logw).round()
    assert set(weights.unique().tolist()) <= {1.0, 2.0}
    assert (weights == 2).any() and (weights == 1).any()
