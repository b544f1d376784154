"""The network can learn: overfitting one generated scene at 4 mm on the CPU drives every loss term down,
and decoding that scene (DBSCAN on the votes, aggregation, batched ICP) recovers each well-seen
instance within 1 cm and 10 degrees (the rotation error taken over the part's symmetries).

The rotation term is the symmetric one (TargetConfig.rot_loss "symmetric"): with the paper's
Chamfer term a hex nut of this scene stayed 28 degrees off its nearest symmetric equivalent after
150 steps, as a directly optimised rotation does under Chamfer (local minima between equivalents;
see losses.py), so the test would pass or fail by the scene drawn."""
import numpy as np
import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.symmetry import symmetry_transformations
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import DecodeConfig, ModelConfig, TargetConfig
from sdt6d_warp.model.criterion import SDT6DCriterion
from sdt6d_warp.model.decode import decode
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.losses import total_loss
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D
from sdt6d_warp.model.targets import BatchGT

PARTS = ["hex_nut", "angle_bracket", "spur_gear"]
STEPS = 250
SCENE_SEED = 4
ROT_LOSS = "symmetric"


def rotation_error_deg(R_est, R_gt, part) -> float:
    """Smallest angle between R_est and R_gt S over the part's symmetries S (BOP's set)."""
    syms = symmetry_transformations(part.model_info(), max_sym_disc_step=0.05)
    best = 180.0
    for s in syms:
        D = R_est.T @ R_gt @ s["R"]
        best = min(best, np.degrees(np.arccos(np.clip((np.trace(D) - 1) / 2, -1, 1))))
    return best


def test_overfits_one_scene_and_decodes_its_poses():
    # one thread and torch's deterministic kernels: the run is the same every time (threaded
    # index_put accumulation would otherwise vary the sums and with them the 100-step outcome)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        _overfit_and_decode()
    finally:
        torch.use_deterministic_algorithms(False)
        torch.set_num_threads(threads)


def _overfit_and_decode():
    torch.manual_seed(0)
    lib = PartLibrary(PARTS)
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=3, image_sizes=((256, 208),)), num_objects=4)
    sample = gen.generate(seed=SCENE_SEED).sample
    objects = ObjectSet.from_part_library(lib, surface_count=1024, rot_count=64)
    cfg = ModelConfig(representation="pc", voxel_size=0.004, num_classes=3, stem_channels=16, roi_channels=(16, 32),
                      obj_channels=32, obj_blocks=1, cls_hidden=32, topk_min=64, topk_max=4096, pose_channels=32,
                      pose_stages=1, attn_heads=4)
    tc = TargetConfig(model_points=1024, rot_points=64, rot_max_voxels=512, rot_loss=ROT_LOSS)
    fused = SceneFuser("pc", 0.004).fuse_sample(sample)
    x = batch_scenes([fused], cfg)
    gt = BatchGT.from_scenes([sample.poses_m2w], [objects.class_of(sample.obj_ids)])
    model = SDT6D(cfg)
    crit = SDT6DCriterion(cfg, tc, objects)
    instance = crit.assign(x, gt)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    history = []
    for _ in range(STEPS):
        out = model(x, force_keep=instance >= 0)
        terms, _ = crit(x, out, gt, instance)
        opt.zero_grad()
        total_loss(terms, tc.loss_weights).backward()
        opt.step()
        history.append({k: float(v) for k, v in terms.items()})
    first, last = history[0], history[-1]
    for term in ("roi", "obj", "cls", "t"):
        assert last[term] < 0.1 * first[term], (term, first[term], last[term])
    # the Chamfer term has a floor: 64 samples of a surface are not symmetric even where the part is
    assert last["rot"] < 0.9 * first["rot"] and last["rot"] < 0.5

    model.eval()
    with torch.no_grad():
        out = model(x)
    det = decode(x, out, objects, DecodeConfig(), [fused.icp_points])
    seen = [g for g in range(len(sample.obj_ids)) if int((instance == g).sum()) >= 30]
    assert len(seen) >= 2
    for g in seen:
        part = lib.by_id[int(sample.obj_ids[g])]
        T_gt = sample.poses_m2w[g]
        same = np.flatnonzero(det.obj_ids.numpy() == part.obj_id)
        assert len(same), f"instance {g} ({part.name}) not detected"
        d = np.linalg.norm(det.poses.numpy()[same, :3, 3] - T_gt[:3, 3], axis=1)
        k = same[int(d.argmin())]
        assert d.min() < 0.01, (part.name, d.min())
        assert rotation_error_deg(det.poses.numpy()[k, :3, :3].astype(np.float64), T_gt[:3, :3], part) < 10.0
    assert len(det) <= len(sample.obj_ids) + 1
