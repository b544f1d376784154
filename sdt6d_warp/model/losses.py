"""The loss terms of SDT-6D (paper Eq. 4, 6, 9, Sec. 3.4 and 3.6), each returned by name.

  roi  Gaussian focal loss on the coarse heatmap (Eq. 4, CornerNet): for target H and prediction
       H_hat, -H (1 - H_hat)^gamma log H_hat - (1 - H)^alpha H_hat^gamma log(1 - H_hat), summed and
       divided by the number of coarse voxels with H > 0.5 (at least 1)
  obj  sigmoid focal loss (RetinaNet) on the objectness of I, summed and divided by the positives
  cls  weighted cross-entropy over I (weights from the batch's class frequencies, config)
  t    smooth L1 on the translation offsets of the object voxels of I', in units of offset_unit
  rot  Chamfer distance between the model points rotated by the predicted and by the target
       rotation (PyTorch3D's squared form, in offset_unit^2), over the object voxels of I' (a
       random subset of at most rot_max_voxels); symmetric objects need no special case. Or
       (TargetConfig.rot_loss "symmetric") the squared point distance to the nearest symmetric
       equivalent of the target, with the models' BOP symmetries: Chamfer between samples of a
       symmetric part has local minima away from every equivalent (measured: a directly
       optimised rotation of the hex nut stalls 57 degrees off), this loss has none
The total is sum(lambda_k L_k) with the paper's lambda = (1, 3, 2, 3, 1). Predictions are read in
float32 whatever the autocast dtype. A term with nothing to supervise is an exact zero that stays
connected to the graph (so every parameter still gets a gradient, as DDP wants).

For the Chamfer term the nearest-neighbour indices are found without autograd (in chunks, so the
V x P x P distance tensor never exists whole) and the loss is the mean squared distance to them:
the same value and the same (sub)gradient as min over a cdist, at O(V P) memory.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

CHAMFER_CHUNK_ELEMS = 1 << 24


def _connected_zero(*tensors: torch.Tensor) -> torch.Tensor:
    return sum(t.float().sum() * 0.0 for t in tensors)


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Eq. 4 summed over voxels and divided by max(1, count(target > 0.5))."""
    if logits.numel() == 0:
        return _connected_zero(logits)
    logits = logits.float()
    p = torch.sigmoid(logits)
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    loss = -target * (1 - p).pow(gamma) * log_p - (1 - target).pow(alpha) * p.pow(gamma) * log_not_p
    return loss.sum() / (target > 0.5).sum().clamp(min=1)


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """RetinaNet's focal loss summed over voxels and divided by max(1, positives)."""
    if logits.numel() == 0:
        return _connected_zero(logits)
    logits = logits.float()
    target = target.float()
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t).pow(gamma)
    if alpha >= 0:
        loss = loss * (alpha * target + (1 - alpha) * (1 - target))
    return loss.sum() / target.sum().clamp(min=1)


def class_weights(target: torch.Tensor, num_channels: int, weighting: str) -> torch.Tensor | None:
    """ENet's 1 / ln(1.02 + f_c) per class present (f_c: frequency among the voxels), or None."""
    if weighting == "none":
        return None
    freq = torch.bincount(target, minlength=num_channels).float() / max(target.numel(), 1)
    return 1.0 / torch.log(1.02 + freq)


def weighted_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weighting: str) -> torch.Tensor:
    if logits.shape[0] == 0:
        return _connected_zero(logits)
    weight = class_weights(target, logits.shape[1], weighting)
    return F.cross_entropy(logits.float(), target, weight=weight)


def offset_loss(pred: torch.Tensor, target: torch.Tensor, unit: float, beta: float) -> torch.Tensor:
    """Smooth L1 per coordinate, summed over xyz, mean over voxels; offsets in metres."""
    if pred.shape[0] == 0:
        return _connected_zero(pred)
    per = F.smooth_l1_loss(pred.float() / unit, target.float() / unit, beta=beta / unit, reduction="none")
    return per.sum(1).mean()


@torch.no_grad()
def _nearest_index(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(V, P) index into b's points of each point of a (batched over V), chunked over V."""
    v, p, _ = a.shape
    q = b.shape[1]
    step = max(1, CHAMFER_CHUNK_ELEMS // max(p * q, 1))
    out = torch.empty((v, p), dtype=torch.long, device=a.device)
    for s in range(0, v, step):
        out[s:s + step] = torch.cdist(a[s:s + step], b[s:s + step]).argmin(dim=2)
    return out


def chamfer_rotation_loss(R_pred: torch.Tensor, R_true: torch.Tensor, points: torch.Tensor, unit: float) -> torch.Tensor:
    """Mean over voxels of the symmetric squared Chamfer distance between points R_pred^T-rotated
    and R_true-rotated. R_pred, R_true (V, 3, 3); points (V, P, 3) model points per voxel."""
    if R_pred.shape[0] == 0:
        return _connected_zero(R_pred)
    pts = points.float() / unit
    a = torch.einsum("vij,vpj->vpi", R_pred.float(), pts)
    b = torch.einsum("vij,vpj->vpi", R_true.float(), pts)
    ab = _nearest_index(a.detach(), b)
    ba = _nearest_index(b, a.detach())
    gather = lambda x, idx: torch.gather(x, 1, idx[..., None].expand(-1, -1, 3))  # noqa: E731
    forward = (a - gather(b, ab)).square().sum(-1).mean(1)
    backward = (b - gather(a, ba)).square().sum(-1).mean(1)
    return (forward + backward).mean()


def symmetric_rotation_loss(R_pred: torch.Tensor, R_true: torch.Tensor, points: torch.Tensor,
                            symmetries: torch.Tensor, unit: float) -> torch.Tensor:
    """Mean over voxels of min over the object's symmetries S of mean_p |R_pred p - R_true S p|^2
    (ADD-S with the BOP symmetry set, in offset_unit^2): smooth, and exactly zero at every
    symmetric equivalent. With Sigma = mean_p p p^T the point mean is trace(D Sigma D^T), D =
    R_pred - R_true S, so no point-by-point tensor is built. symmetries (V, S, 3, 3)."""
    if R_pred.shape[0] == 0:
        return _connected_zero(R_pred)
    pts = points.float() / unit
    sigma = torch.einsum("vpi,vpj->vij", pts, pts) / pts.shape[1]
    D = R_pred.float()[:, None] - torch.einsum("vij,vsjk->vsik", R_true.float(), symmetries.float())
    per_sym = torch.einsum("vsij,vjk,vsik->vs", D, sigma, D)
    return per_sym.min(dim=1).values.mean()


def total_loss(terms: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    return sum(weights[k] * v for k, v in terms.items())


def rotation_subset(count: int, limit: int, generator: torch.Generator | None, device) -> torch.Tensor:
    """Indices of at most `limit` of `count` items, uniformly at random without replacement
    (all of them, in order, when count <= limit)."""
    if count <= limit:
        return torch.arange(count, device=device)
    perm = torch.randperm(count, generator=generator, device="cpu" if generator is None else generator.device)
    return perm[:limit].sort().values.to(device)

