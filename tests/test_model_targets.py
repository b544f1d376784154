"""Targets of the network against hand computation and dense numpy references: voxel assignment,
class and offset targets, and the RoI heatmap H of Eq. 3, on an analytic scene of one or two boxes
with known poses."""
import numpy as np
import pytest
import torch

from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.targets import BatchGT, assign_voxels, class_targets, offset_targets, roi_heatmap
from sdt6d_warp.sparse import SparseTensor, voxel_centers


def box_mesh(size):
    hx, hy, hz = np.asarray(size) / 2
    V = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)], float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture
def objects():
    # class 0: a 40 x 20 x 10 mm box; class 1: a 20 mm cube whose bounding-box centre is offset
    # from its model origin by (5, 0, 0) mm (so the vote target is not the model origin)
    V0, F0 = box_mesh((0.04, 0.02, 0.01))
    V1, F1 = box_mesh((0.02, 0.02, 0.02))
    V1 = V1 + [0.005, 0, 0]
    return ObjectSet.from_meshes([7, 9], [(V0, F0), (V1, F1)], [np.linalg.norm([0.04, 0.02, 0.01]),
                                 np.linalg.norm([0.02] * 3)], [[0, 0, 0], [0.005, 0, 0]], surface_count=4000,
                                 rot_count=64)


def grid_tensor(lo, hi, voxel, batch_size=1, device="cpu"):
    """Every voxel of a box [lo, hi) per scene, as a SparseTensor with origin lo."""
    n = np.round((np.asarray(hi) - np.asarray(lo)) / voxel).astype(int)
    sites = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    idx = np.concatenate([np.concatenate([np.full((len(sites), 1), b), sites], 1) for b in range(batch_size)])
    t = torch.as_tensor(idx, dtype=torch.int32, device=device)
    return SparseTensor(torch.zeros(len(t), 1, device=device), t, n.tolist(), batch_size, voxel_size=voxel,
                        origin=torch.tensor(lo, dtype=torch.float64, device=device))


def posed_points(objects, gt):
    """(G, S_c, 3) per instance: its class's surface samples posed (numpy, float64)."""
    pts = objects.surface_points.double().numpy()
    cls = objects.surface_batch.numpy()
    out = []
    for T, c in zip(gt.poses.double().numpy(), gt.classes.numpy()):
        p = pts[cls == c]
        out.append(p @ T[:3, :3].T + T[:3, 3])
    return out


def test_assignment_classes_and_offsets_match_dense_reference(objects, device):
    poses = [pose(rot_z(0.3), [0.0, 0.0, 0.02]), pose(rot_z(-1.0), [0.045, 0.01, 0.02])]
    gt = BatchGT.from_scenes([np.stack(poses)], [[0, 1]], device=device)
    x = grid_tensor([-0.04, -0.03, 0.0], [0.08, 0.04, 0.04], 0.004, device=device)
    d_obj = 0.003
    inst = assign_voxels(x, gt, objects.to(device), d_obj).cpu().numpy()

    centres = voxel_centers(x).cpu().numpy()
    posed = posed_points(objects, gt.to("cpu"))
    dist = np.stack([np.sqrt(((centres[:, None, :] - p[None]) ** 2).sum(-1)).min(1) for p in posed], 1)
    ref = np.where(dist.min(1) <= d_obj, dist.argmin(1), -1)
    # float32 in the kernel: a voxel within 1e-6 m of the threshold or of a tie may go either way
    clear = (np.abs(dist.min(1) - d_obj) > 1e-6) & (np.abs(dist[:, 0] - dist[:, 1]) > 1e-6)
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(inst[clear], ref[clear])
    assert (ref == 0).sum() > 20 and (ref == 1).sum() > 20

    cls = class_targets(torch.as_tensor(inst, device=device), gt).cpu().numpy()
    np.testing.assert_array_equal(cls, np.where(inst >= 0, np.array([1, 2])[np.maximum(inst, 0)], 0))

    off = offset_targets(voxel_centers(x), torch.as_tensor(inst, device=device), gt, objects.to(device)).cpu().numpy()
    # instance centres by hand: box 0 centred on its origin; box 1's bbox centre is R (5, 0, 0) mm + t
    c1 = rot_z(-1.0) @ np.array([0.005, 0, 0]) + [0.045, 0.01, 0.02]
    want = np.where(inst[:, None] == 0, np.array([0.0, 0.0, 0.02]) - centres,
                    np.where(inst[:, None] == 1, c1 - centres, 0.0))
    np.testing.assert_allclose(off, want, atol=1e-6)


def test_roi_heatmap_against_hand_computation_and_dense_reference(objects, device):
    # one 20 mm cube (class 1) at t = (0, 0, 0.05): it spans [-5, 15] x [-10, 10] x [40, 60] mm and
    # its bounding-box centre is (5, 0, 50) mm
    gt = BatchGT.from_scenes([pose(np.eye(3), [0.0, 0.0, 0.05])[None]], [[1]], device=device)
    coarse = grid_tensor([-0.1, -0.1, 0.0], [0.1, 0.1, 0.1], 0.02, device=device)
    sc, sb = 0.03, 0.02
    H = roi_heatmap(coarse, gt, objects.to(device), sc, sb).cpu().numpy()
    sites = coarse.indices[:, 1:].cpu().numpy()

    def at(site):
        return H[int(np.flatnonzero((sites == site).all(1))[0])]

    # site (6, 6, 3) has its centre at (30, 30, 70) mm: beyond the corner (15, 10, 60) on every
    # axis, so the nearest surface point is that corner (a vertex, always sampled):
    # d_b^2 = 15^2 + 20^2 + 10^2 = 725 mm^2, d_c^2 = 25^2 + 30^2 + 20^2 = 1925 mm^2,
    # H = (exp(-1925 / 900) + exp(-725 / 400)) / 2 = (0.11776 + 0.16324) / 2 = 0.14050
    assert at([6, 6, 3]) == pytest.approx(0.14050, abs=5e-5)
    # site (5, 4, 2), centre (10, -10, 50) mm, lies on the face y = -10 mm: d_b = 0 up to the
    # sample spacing (< 1 mm here), d_c^2 = 25 + 100 = 125 mm^2
    assert at([5, 4, 2]) == pytest.approx(0.5 * (np.exp(-125 / 900) + 1.0), abs=2e-3)
    # far away, (-90, -90, 10) mm: both Gaussians vanish
    assert at([0, 0, 0]) < 1e-6

    # every voxel against a dense numpy evaluation of Eq. 3
    centres = voxel_centers(coarse).cpu().numpy()
    posed = posed_points(objects, gt.to("cpu"))[0]
    db2 = ((centres[:, None, :] - posed[None]) ** 2).sum(-1).min(1)
    dc2 = ((centres - [0.005, 0.0, 0.05]) ** 2).sum(1)
    want = 0.5 * (np.exp(-dc2 / sc ** 2) + np.where(db2 <= (4 * sb) ** 2, np.exp(-db2 / sb ** 2), 0.0))
    np.testing.assert_allclose(H, want, atol=2e-6)


def test_scenes_do_not_see_each_others_instances(objects, device):
    # the same box in scene 0 only: voxels of scene 1 at the same place stay background
    gt = BatchGT.from_scenes([pose(np.eye(3), [0, 0, 0.02])[None], np.zeros((0, 4, 4))], [[0], []], device=device)
    x = grid_tensor([-0.03, -0.02, 0.0], [0.03, 0.02, 0.04], 0.004, batch_size=2, device=device)
    inst = assign_voxels(x, gt, objects.to(device), 0.003).cpu().numpy()
    b = x.indices[:, 0].cpu().numpy()
    assert (inst[b == 0] == 0).sum() > 10
    assert np.all(inst[b == 1] == -1)
    coarse = grid_tensor([-0.04, -0.04, 0.0], [0.04, 0.04, 0.04], 0.02, batch_size=2, device=device)
    H = roi_heatmap(coarse, gt, objects.to(device), 0.006, 0.004).cpu().numpy()
    cb = coarse.indices[:, 0].cpu().numpy()
    assert H[cb == 0].max() > 0.1 and np.all(H[cb == 1] == 0)
