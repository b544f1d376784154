"""The foundations chained as SDT-6D uses them: a generated multi-view bin scene is fused into
the sparse TSDF, its P_sdf voxelized into a SparseTensor that runs through the sparse layers,
the nearest-surface query gives per-voxel training targets, DBSCAN groups centre votes, and the
batched ICP refines perturbed poses, scored with the BOP MSSD. Each step checks its outcome
against the scene's ground truth, so a broken interface between two modules fails here."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sdt6d_warp.cluster import dbscan  # noqa: E402
from sdt6d_warp.data.pile import surface_samples  # noqa: E402
from sdt6d_warp.data.symmetry import scale_symmetries, symmetry_transformations  # noqa: E402
from sdt6d_warp.data.synth import CameraRig, SceneGenerator  # noqa: E402
from sdt6d_warp.icp import batched_icp  # noqa: E402
from sdt6d_warp.metrics.pose_error import mssd  # noqa: E402
from sdt6d_warp.nearest import nearest_surface  # noqa: E402
from sdt6d_warp.sparse import SparseConv3d, SparseInverseConv3d, SubMConv3d, voxel_centers, voxelize  # noqa: E402
from sdt6d_warp.tsdf import SparseTSDF, fuse_point_cloud  # noqa: E402

VOXEL = 0.005


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_scene_to_refined_poses(device):
    gen = SceneGenerator(rig=CameraRig(num_cameras=4, image_sizes=((320, 256),)), num_objects=6, device=device)
    scene = gen.generate(seed=6)
    s = scene.sample
    lib = gen.library

    # fusion -> P_sdf -> SparseTensor (one sparse voxel per TSDF voxel on the same grid)
    vol = SparseTSDF(VOXEL, max_blocks=20000, device=device)
    vol.integrate_views(s.depths, s.Ks, s.T_w2c, depth_scale=1.0)
    p_sdf = torch.as_tensor(vol.to_points_sdf(), device=device)
    x, point_to_voxel, _origin = voxelize(p_sdf[:, :3], p_sdf[:, 3:], VOXEL)
    assert len(x) == len(p_sdf)
    assert torch.unique(point_to_voxel).numel() == len(p_sdf)
    torch.testing.assert_close(voxel_centers(x)[point_to_voxel], p_sdf[:, :3].double(), atol=1e-6, rtol=0)

    # a U-Net step: submanifold, strided down, inverse back up to exactly the input sites
    torch.manual_seed(0)
    net_in = SubMConv3d(1, 8, 3, indice_key="subm0").to(device)
    down = SparseConv3d(8, 16, 3, stride=2, padding=1, indice_key="down0").to(device)
    up = SparseInverseConv3d(16, 8, 3, indice_key="down0").to(device)
    y = up(down(net_in(x)))
    assert y.features.shape == (len(x), 8) and torch.isfinite(y.features).all()
    same_sites = torch.equal(torch.unique(y.indices, dim=0), torch.unique(x.indices, dim=0))
    assert same_sites
    y.features.square().mean().backward()
    assert net_in.weight.grad is not None and torch.isfinite(net_in.weight.grad).all()

    # nearest-surface targets: near-surface voxels belong to a posed part or to the bin
    models, model_batch = [], []
    classes = scene.pile.class_index
    rng = np.random.default_rng(0)
    for k, part in enumerate(lib.parts):
        pts = surface_samples(part.vertices, part.faces, 2048, rng)
        models.append(pts)
        model_batch.append(np.full(len(pts), k))
    model_points = np.concatenate(models).astype(np.float32)
    model_batch = np.concatenate(model_batch).astype(np.int32)
    poses = s.poses_m2w
    centres = voxel_centers(x).float()
    _, instance, dist = nearest_surface(centres, torch.as_tensor(model_points, device=device),
                                        torch.as_tensor(model_batch, device=device), torch.as_tensor(poses, device=device),
                                        torch.as_tensor(classes, device=device), max_distance=2 * VOXEL)
    instance, dist = instance.cpu().numpy(), dist.cpu().numpy()
    surface = np.abs(x.features[:, 0].detach().cpu().numpy()) < 0.2  # x's voxel order
    assert (instance[surface] >= 0).mean() > 0.05  # most of the surface is bin floor and walls
    assert np.all(dist[instance >= 0] <= 2 * VOXEL + 1e-6)
    # the renderer's instance masks, the generator's poses and the query agree: pixels of part b
    # in view 0 back-project onto part b
    mask = s.instance_masks[0]
    depth = s.depths[0]
    v, u = np.nonzero((mask >= 0) & (depth > 0))
    z = depth[v, u].astype(np.float64)
    cam = np.linalg.inv(s.Ks[0]) @ np.stack([u * z, v * z, z])
    world = (np.linalg.inv(s.T_w2c[0]) @ np.vstack([cam, np.ones_like(z)]))[:3].T
    _, pixel_owner, _ = nearest_surface(world.astype(np.float32), model_points, model_batch, poses, classes,
                                        max_distance=0.005)
    assert (np.asarray(pixel_owner) == mask[v, u]).mean() > 0.9

    # votes for the instance centres, grouped by DBSCAN: one cluster per well-seen instance
    seen = [b for b in range(len(poses)) if (instance == b).sum() >= 30]
    assert len(seen) >= 3
    voters = np.isin(instance, seen)
    votes = poses[instance[voters], :3, 3] + np.random.default_rng(1).normal(0, 0.0005, (voters.sum(), 3))
    labels = dbscan(torch.as_tensor(votes, dtype=torch.float32, device=device), eps=0.003, min_samples=10).cpu().numpy()
    assert len(set(labels.tolist()) - {-1}) == len(seen)
    for b in seen:
        mine = labels[instance[voters] == b]
        assert (mine == np.bincount(mine[mine >= 0]).argmax()).mean() > 0.95

    # batched ICP from 8 deg / 4 mm off, against the instances' points of the fused cloud
    points = np.asarray(fuse_point_cloud(s.depths, s.Ks, s.T_w2c, depth_scale=1.0))
    _, owner, _ = nearest_surface(points, model_points, model_batch, poses, classes, max_distance=VOXEL)
    owner = np.asarray(owner)
    keep = np.isin(owner, seen)
    remap = {b: i for i, b in enumerate(seen)}
    scene_batch = np.array([remap[b] for b in owner[keep]], dtype=np.int32)
    T_gt = poses[seen]
    T0 = T_gt.copy()
    for i in range(len(seen)):
        T0[i, :3, :3] = rotation(rng.normal(size=3), np.radians(8)) @ T_gt[i, :3, :3]
        T0[i, :3, 3] += rng.normal(size=3) / np.sqrt(3) * 0.004
    result = batched_icp(torch.as_tensor(points[keep], device=device), torch.as_tensor(scene_batch, device=device),
                         torch.as_tensor(model_points, device=device), torch.as_tensor(model_batch, device=device),
                         torch.as_tensor(T0, device=device), instance_model=torch.as_tensor(classes[seen], device=device),
                         max_iterations=30, max_correspondence_distance=0.01)
    T_icp = result[0].cpu().numpy()
    before, after = [], []
    for i, b in enumerate(seen):
        part = lib.parts[classes[b]]
        syms = scale_symmetries(symmetry_transformations(part.model_info(), 0.01), 1e-3)
        before.append(mssd(T0[i, :3, :3], T0[i, :3, 3:], T_gt[i, :3, :3], T_gt[i, :3, 3:], part.vertices, syms))
        after.append(mssd(T_icp[i, :3, :3], T_icp[i, :3, 3:], T_gt[i, :3, :3], T_gt[i, :3, 3:], part.vertices, syms))
    before, after = np.array(before), np.array(after)
    # depth noise (about 1 mm at these distances) and one-sided views bound what ICP can reach
    assert np.all(after < 0.6 * before), (before, after)
    assert np.median(after) < 0.002 and after.max() < 0.004, after
    assert np.all(result[1].cpu().numpy() > 0.9)  # fitness: the instance's points found the model
