"""The SDT-6D network end to end on a tiny generated scene: shapes and finite gradients through every
stage, the index chains between the voxel sets, empty selections (no RoI voxel kept, K = 0), the
RoI-only warm-up forward, and bf16 autocast on CUDA."""
import pytest
import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import ModelConfig, TargetConfig
from sdt6d_warp.model.criterion import LOSS_TERMS, SDT6DCriterion
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D
from sdt6d_warp.model.targets import BatchGT
from sdt6d_warp.sparse import coarsen

PARTS = ["hex_nut", "angle_bracket", "spur_gear"]


def small_config(representation="pc", **kw):
    base = dict(representation=representation, voxel_size=0.004, num_classes=len(PARTS), stem_channels=8,
                roi_channels=(8, 16), obj_channels=16, obj_blocks=1, cls_hidden=16, topk_min=32, topk_max=2000,
                pose_channels=16, pose_stages=1, attn_heads=2)
    base.update(kw)
    return ModelConfig(**base)


@pytest.fixture(scope="module")
def scenes():
    lib = PartLibrary(PARTS)
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=2, image_sizes=((192, 160),)), num_objects=(3, 4))
    return lib, [gen.generate(seed=11, scene_index=i).sample for i in range(2)]


def make_batch(scenes, representation, device):
    lib, samples = scenes
    objects = ObjectSet.from_part_library(lib, surface_count=512, rot_count=32)
    fuser = SceneFuser(representation, 0.004, device)
    x = batch_scenes([fuser.fuse_sample(s) for s in samples], ModelConfig(representation=representation, voxel_size=0.004))
    gt = BatchGT.from_scenes([s.poses_m2w for s in samples], [objects.class_of(s.obj_ids) for s in samples], device)
    return x, gt, objects.to(device)


@pytest.mark.parametrize("representation", ["pc", "tsdf"])
def test_every_stage_has_shapes_and_finite_gradients(scenes, representation, device):
    torch.manual_seed(0)
    x, gt, objects = make_batch(scenes, representation, device)
    cfg = small_config(representation)
    assert x.features.shape[1] == cfg.in_channels and x.batch_size == 2
    model = SDT6D(cfg).to(device)
    crit = SDT6DCriterion(cfg, TargetConfig(rot_points=32, rot_max_voxels=200, model_points=512), objects)
    instance = crit.assign(x, gt)
    assert (instance >= 0).sum() > 50
    out = model(x, force_keep=instance >= 0)

    coarse, _ = coarsen(x, cfg.coarse_factor)
    assert out.roi.logits.shape == (len(coarse),)
    M, K = len(out.lifted_index), len(out.selected)
    assert out.obj_logits.shape == (M,) and out.cls_logits.shape == (M, cfg.num_classes + 1)
    assert out.offsets.shape == (K, 3) and out.rot6d.shape == (K, 6) and out.rotations.shape == (K, 3, 3)
    # index chains: I' within I within the input voxels, ascending, every forced GT voxel of I kept
    assert torch.all(out.lifted_index[1:] > out.lifted_index[:-1]) and torch.all(out.selected[1:] > out.selected[:-1])
    forced = torch.nonzero((instance >= 0)[out.lifted_index]).squeeze(1)
    assert torch.isin(forced, out.selected).all()
    # the lifted voxels are exactly those whose coarse parent was kept
    kept_fine = torch.nonzero(out.roi.keep[out.roi.fine_to_coarse]).squeeze(1)
    assert torch.equal(kept_fine, out.lifted_index)

    terms, stats = crit(x, out, gt, instance)
    assert set(terms) == set(LOSS_TERMS)
    assert all(torch.isfinite(v) and v > 0 for v in terms.values()), terms
    sum(terms.values()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert 0.0 <= float(stats["roi_recall"]) <= 1.0


def test_empty_selections_flow_through(scenes, device):
    torch.manual_seed(1)
    x, gt, objects = make_batch(scenes, "pc", device)
    cfg = small_config(topk_min=0)
    model = SDT6D(cfg).to(device)
    crit = SDT6DCriterion(cfg, TargetConfig(rot_points=32, model_points=512), objects)
    instance = crit.assign(x, gt)

    # no coarse voxel kept: H_hat ~ 0, a = sigmoid(beta (0 - eps)) < kappa
    with torch.no_grad():
        model.roi.head.bias.fill_(-30.0)
    out = model(x)
    assert not out.roi.keep.any() and len(out.lifted_index) == 0 and len(out.selected) == 0
    assert out.offsets.shape == (0, 3) and out.rotations.shape == (0, 3, 3)
    terms, _ = crit(x, out, gt, instance)
    total = sum(terms.values())
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None for p in model.parameters())

    # every coarse voxel kept but no voxel above tau with K_min = 0: K = 0
    model.zero_grad()
    with torch.no_grad():
        model.roi.head.bias.fill_(30.0)
        model.objectness.obj_logit.bias.fill_(-30.0)
    out = model(x)
    assert len(out.lifted_index) == len(x) and len(out.selected) == 0
    terms, _ = crit(x, out, gt, instance)
    sum(terms.values()).backward()
    assert terms["t"].item() == 0.0 and terms["rot"].item() == 0.0


def test_roi_only_forward_for_the_warm_up(scenes, device):
    x, gt, objects = make_batch(scenes, "pc", device)
    cfg = small_config()
    model = SDT6D(cfg).to(device)
    out = model(x, stages="roi")
    assert out.obj_logits is None and out.selected is None
    crit = SDT6DCriterion(cfg, TargetConfig(model_points=512), objects)
    terms, _ = crit(x, out, gt, crit.assign(x, gt))
    assert set(terms) == {"roi"}
    terms["roi"].backward()
    assert model.roi.head.weight.grad is not None and model.pose.translation[0].weight.grad is None


def test_input_checks(scenes):
    x, _, _ = make_batch(scenes, "pc", "cpu")
    model = SDT6D(small_config(voxel_size=0.002))
    with pytest.raises(ValueError, match="voxel_size"):
        model(x)
    with pytest.raises(ValueError, match="stages"):
        SDT6D(small_config())(x, stages="pose")


def test_bf16_autocast_matches_fp32(scenes, cuda_device):
    torch.manual_seed(2)
    x, gt, objects = make_batch(scenes, "pc", cuda_device)
    model = SDT6D(small_config()).to(cuda_device).eval()
    with torch.no_grad():
        ref = model(x)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            low = model(x)
    torch.testing.assert_close(low.roi.logits.float(), ref.roi.logits.float(), atol=0.1, rtol=0.05)
    if torch.equal(low.selected, ref.selected):
        rel = (low.offsets - ref.offsets).norm() / ref.offsets.norm().clamp(min=1e-9)
        assert rel < 0.05
