"""Objectness heatmap, the objectness-conditioned class head, and adaptive top-K (paper Sec. 3.4).

On the lifted set I a trunk of residual SubM blocks builds fine features. Two branches leave it:
the objectness branch (a residual block, then a linear logit per voxel: H_obj of Eq. 6) and the
class branch (a residual block to the class width); the objectness branch's features go through
a linear layer and are added as a bias to the class branch's intermediate features before the
class logits (num_classes + 1 channels, channel 0 background), as the paper conditions the
classifier on the objectness prior.

Adaptive top-K keeps, per scene, the K voxels of highest objectness with
K = clamp(count(p_obj > tau), K_min, K_max) (and never more than the scene has): the set I'. In
training, `force_keep` adds ground-truth object voxels that top-K missed, so the pose head sees
objects before objectness is good. Everything is vectorised over scenes: one sort by
(scene, -p_obj) and a rank within each scene.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..sparse.tensor import SparseTensor
from .blocks import ResidualBlock, residual_stack, run_stack
from .config import ModelConfig


@dataclass
class ObjectnessOutput:
    trunk: SparseTensor  # the trunk's features on I
    obj_features: torch.Tensor  # (M, C) the objectness branch's features
    obj_logits: torch.Tensor  # (M,)
    cls_logits: torch.Tensor  # (M, num_classes + 1)


class ObjectnessHead(nn.Module):
    def __init__(self, config: ModelConfig, in_channels: int):
        super().__init__()
        c, norm = config.obj_channels, config.norm
        self.trunk = residual_stack(in_channels, c, max(config.obj_blocks, 1), "lifted", norm)
        self.obj_branch = ResidualBlock(c, c, "lifted", norm)
        self.obj_logit = nn.Linear(c, 1)
        self.cls_branch = ResidualBlock(c, config.cls_hidden, "lifted", norm)
        self.obj_to_cls = nn.Linear(c, config.cls_hidden)
        self.cls_logit = nn.Linear(config.cls_hidden, config.num_classes + 1)
        # focal-loss prior (RetinaNet): start at p_obj = 0.01 so the many background voxels do not
        # swamp the first steps
        nn.init.constant_(self.obj_logit.bias, -4.595)

    def forward(self, lifted: SparseTensor) -> ObjectnessOutput:
        trunk = run_stack(self.trunk, lifted)
        obj = self.obj_branch(trunk)
        cls = self.cls_branch(trunk)
        cls_hidden = torch.relu(cls.features + self.obj_to_cls(obj.features))
        return ObjectnessOutput(trunk, obj.features, self.obj_logit(obj.features).squeeze(1),
                                self.cls_logit(cls_hidden))


def ranks_within(groups: torch.Tensor, score: torch.Tensor, num_groups: int) -> torch.Tensor:
    """(M,) rank of each element inside its group (0 = highest score; ties go to the lower
    index): one stable sort by (group, -score). groups (M,) int64 in 0..num_groups-1."""
    order = torch.argsort(-score, stable=True)
    order = order[torch.argsort(groups[order], stable=True)]
    counts = torch.bincount(groups, minlength=num_groups)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(groups)
    rank[order] = torch.arange(len(groups), device=groups.device) - start[groups[order]]
    return rank


def adaptive_topk(scores: torch.Tensor, batch: torch.Tensor, batch_size: int, tau: float, k_min: int, k_max: int,
                  force_keep: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (ascending) of the voxels kept per scene: the K_b highest `scores` of scene b with
    K_b = min(clamp(count(scores_b > tau), k_min, k_max), n_b), plus every `force_keep` voxel.

    scores (M,) in [0, 1]; batch (M,) scene of each voxel. Ties in score go to the lower index.
    """
    m = scores.shape[0]
    device = scores.device
    if m == 0:
        return torch.zeros(0, dtype=torch.long, device=device)
    batch = batch.long()
    s = scores.detach().float()
    n_b = torch.bincount(batch, minlength=batch_size)
    above = torch.bincount(batch, weights=(s > tau).float(), minlength=batch_size).long()
    k_b = torch.minimum(above.clamp(min=k_min, max=k_max), n_b)
    keep = ranks_within(batch, s, batch_size) < k_b[batch]
    if force_keep is not None:
        keep |= force_keep.to(device=device, dtype=torch.bool)
    return torch.nonzero(keep).squeeze(1)
