"""Loss terms, the 6D rotation map and adaptive top-K against hand computation and plain torch
references written here."""
import math

import numpy as np
import pytest
import torch

from sdt6d_warp.model.heads import adaptive_topk
from sdt6d_warp.model.losses import (chamfer_rotation_loss, gaussian_focal_loss, offset_loss, sigmoid_focal_loss,
                                     weighted_cross_entropy)
from sdt6d_warp.model.pose import rotation_from_6d, rotation_to_6d


def random_rotations(n, gen):
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).reshape(n, 3, 3)


def test_gaussian_focal_loss_by_hand():
    # two voxels: H = 1 with H_hat = 0.8; H = 0.25 with H_hat = 0.5 (alpha 4, gamma 2)
    logits = torch.tensor([math.log(0.8 / 0.2), 0.0])
    target = torch.tensor([1.0, 0.25])
    pos = -1.0 * 0.2 ** 2 * math.log(0.8)
    neg = -0.25 * 0.5 ** 2 * math.log(0.5) - (0.75 ** 4) * 0.5 ** 2 * math.log(0.5)
    # normalised by the voxels with H > 0.5: one
    assert gaussian_focal_loss(logits, target, alpha=4, gamma=2).item() == pytest.approx(pos + neg, rel=1e-6)
    # no voxel above 0.5: divided by 1
    assert gaussian_focal_loss(logits[1:], target[1:], 4, 2).item() == pytest.approx(neg, rel=1e-6)


def test_sigmoid_focal_loss_by_hand():
    p = torch.tensor([0.9, 0.3, 0.2])
    logits = torch.log(p / (1 - p))
    y = torch.tensor([1.0, 1.0, 0.0])
    a, g = 0.25, 2.0
    want = (a * (0.1 ** g) * -math.log(0.9) + a * (0.7 ** g) * -math.log(0.3)
            + (1 - a) * (0.2 ** g) * -math.log(0.8)) / 2  # two positives
    assert sigmoid_focal_loss(logits, y, a, g).item() == pytest.approx(want, rel=1e-5)


def test_weighted_cross_entropy_uses_enet_weights():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(10, 3, generator=gen)
    target = torch.tensor([0] * 7 + [1] * 2 + [2])
    w = 1 / np.log(1.02 + np.array([0.7, 0.2, 0.1]))
    lp = torch.log_softmax(logits, 1).numpy()
    want = -sum(w[t] * lp[i, t] for i, t in enumerate(target.tolist())) / sum(w[t] for t in target.tolist())
    assert weighted_cross_entropy(logits, target, "inverse_log").item() == pytest.approx(want, rel=1e-5)


def test_offset_loss_in_units():
    pred = torch.tensor([[0.001, 0.0, 0.0], [0.0, 0.03, 0.0]])
    target = torch.zeros(2, 3)
    # unit 1 cm, beta 2 mm = 0.2 units: 0.1 units -> 0.5 * 0.1^2 / 0.2 = 0.025; 3 units -> 3 - 0.1
    assert offset_loss(pred, target, unit=0.01, beta=0.002).item() == pytest.approx((0.025 + 2.9) / 2, rel=1e-5)


def test_chamfer_loss_and_gradient_match_dense_cdist():
    gen = torch.Generator().manual_seed(1)
    V, P = 5, 40
    pts = torch.randn(V, P, 3, generator=gen, dtype=torch.float64) * 0.02
    R_true = random_rotations(V, gen)
    r6 = torch.randn(V, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    got = chamfer_rotation_loss(rotation_from_6d(r6), R_true.float(), pts.float(), unit=0.01)
    got.backward()
    g_got = r6.grad.clone()
    r6.grad = None
    # dense reference: PyTorch3D's squared Chamfer (mean over each cloud of the squared distance to
    # the other's nearest point, both directions), written with a full cdist
    a = torch.einsum("vij,vpj->vpi", rotation_from_6d(r6).double(), pts / 0.01)
    b = torch.einsum("vij,vpj->vpi", R_true, pts / 0.01)
    d2 = torch.cdist(a, b).square()
    ref = (d2.min(2).values.mean(1) + d2.min(1).values.mean(1)).mean()
    ref.backward()
    assert got.item() == pytest.approx(ref.item(), rel=1e-5)
    torch.testing.assert_close(g_got, r6.grad, rtol=1e-4, atol=1e-6)


def test_chamfer_is_zero_for_a_symmetry_of_the_points():
    # a square of 4 points is invariant under a quarter turn about z: Chamfer 0 although R differs
    sq = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])[None] * 0.01
    quarter = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])[None]
    assert chamfer_rotation_loss(quarter, torch.eye(3)[None], sq, 0.01).item() == pytest.approx(0.0, abs=1e-10)
    assert chamfer_rotation_loss(quarter, torch.eye(3)[None], sq[:, :3], 0.01).item() > 0.1


def test_rotation_6d_round_trip():
    gen = torch.Generator().manual_seed(2)
    R = random_rotations(100, gen).float()
    back = rotation_from_6d(rotation_to_6d(R))
    torch.testing.assert_close(back, R, atol=1e-5, rtol=0)
    M = rotation_from_6d(torch.randn(100, 6, generator=gen))
    torch.testing.assert_close(M.transpose(1, 2) @ M, torch.eye(3).expand(100, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.det(M), torch.ones(100), atol=1e-5)


@pytest.mark.parametrize("tau,k_min,k_max", [(0.5, 2, 5), (0.1, 0, 100), (0.99, 0, 3), (0.3, 4, 4)])
def test_adaptive_topk_against_per_scene_loop(tau, k_min, k_max, device):
    gen = torch.Generator().manual_seed(3)
    scores = torch.rand(60, generator=gen)
    scores[10] = scores[11]  # a tie: the lower index wins
    batch = torch.tensor([0] * 25 + [2] * 30 + [1] * 5)[torch.randperm(60, generator=gen)]
    force = torch.zeros(60, dtype=torch.bool)
    force[[3, 40]] = True
    got = adaptive_topk(scores.to(device), batch.to(device), 3, tau, k_min, k_max, force.to(device)).cpu()
    want = set(force.nonzero().squeeze(1).tolist())
    for b in range(3):
        idx = [i for i in range(60) if batch[i] == b]
        k = min(max(min(sum(scores[i] > tau for i in idx), k_max), k_min), len(idx))
        ranked = sorted(idx, key=lambda i: (-scores[i].item(), i))
        want |= set(ranked[:int(k)])
    assert got.tolist() == sorted(want)


def test_adaptive_topk_empty():
    assert adaptive_topk(torch.zeros(0), torch.zeros(0, dtype=torch.long), 1, 0.5, 3, 10).numel() == 0
    # nothing above tau and k_min 0: K = 0
    assert adaptive_topk(torch.full((5,), 0.1), torch.zeros(5, dtype=torch.long), 1, 0.5, 0, 10).numel() == 0


def test_symmetric_rotation_loss_against_dense_reference():
    from sdt6d_warp.model.losses import symmetric_rotation_loss

    gen = torch.Generator().manual_seed(4)
    V, P = 6, 50
    pts = torch.randn(V, P, 3, generator=gen, dtype=torch.float64) * 0.02
    R_true = random_rotations(V, gen)
    syms = torch.stack([torch.eye(3, dtype=torch.float64), random_rotations(1, gen)[0],
                        random_rotations(1, gen)[0]]).expand(V, 3, 3, 3)
    r6 = torch.randn(V, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    got = symmetric_rotation_loss(rotation_from_6d(r6), R_true.float(), pts.float(), syms.float(), unit=0.01)
    # dense: every point moved by the prediction and by each symmetric target, min over symmetries
    a = torch.einsum("vij,vpj->vpi", rotation_from_6d(r6).double(), pts / 0.01)
    b = torch.einsum("vij,vsjk,vpk->vspi", R_true, syms, pts / 0.01)
    ref = (a[:, None] - b).square().sum(-1).mean(-1).min(1).values.mean()
    assert got.item() == pytest.approx(ref.item(), rel=1e-5)
    # zero at a symmetric equivalent that is not the target itself
    R_eq = R_true @ syms[:, 1]
    assert symmetric_rotation_loss(R_eq.float(), R_true.float(), pts.float(), syms.float(), 0.01).item() < 1e-8


def test_default_topk_keeps_every_object_voxel_of_a_dense_bin():
    """K follows the scene: 75,000 voxels above tau (a 40-part 2 mm bin has about 72k object
    voxels, benchmarks/measure_topk.py) among 250,000 are all kept under the default bound; a
    bound of 50,000 keeps the 50,000 highest."""
    from sdt6d_warp.model.config import ModelConfig

    c = ModelConfig()
    g = torch.Generator().manual_seed(3)
    n, objects = 250_000, 75_000
    scores = torch.rand(n, generator=g) * c.topk_tau  # background below tau
    hot = torch.randperm(n, generator=g)[:objects]
    scores[hot] = c.topk_tau + (1 - c.topk_tau) * torch.rand(objects, generator=g).clamp(min=1e-6)
    batch = torch.zeros(n, dtype=torch.long)
    kept = adaptive_topk(scores, batch, 1, c.topk_tau, c.topk_min, c.topk_max)
    assert torch.equal(kept, torch.sort(hot).values)
    capped = adaptive_topk(scores, batch, 1, c.topk_tau, c.topk_min, 50_000)
    best = torch.argsort(scores, descending=True, stable=True)[:50_000]
    assert torch.equal(capped, torch.sort(best).values)
