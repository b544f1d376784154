"""The voting pose head (paper Sec. 3.6) and the 6D rotation representation.

On I' (the voxels adaptive top-K kept) the objectness trunk's and branch's features are projected
to the pose width and pass `pose_stages` x (residual SubM block, dual-window transformer block).
Two parallel branches then predict per voxel the translation offset from the voxel centre to its
object's centre (3, in units of `offset_unit` metres, returned in metres) and the rotation in the
continuous 6D representation (Zhou et al., CVPR 2019: the first two columns of R, made orthonormal
by Gram-Schmidt). The rotation branch starts at the identity.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..sparse.tensor import SparseTensor
from .attention import DualWindowBlock
from .blocks import ResidualBlock, mlp
from .config import ModelConfig


def rotation_from_6d(r6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): columns b1 = a1/|a1|, b2 = a2 - (b1.a2) b1 normalised, b3 = b1 x b2,
    where a1 = r6[..., 0:3], a2 = r6[..., 3:6]."""
    a1, a2 = r6[..., 0:3].float(), r6[..., 3:6].float()
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=1e-8)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotation_to_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns (the inverse of rotation_from_6d on rotations)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


@dataclass
class PoseOutput:
    offsets: torch.Tensor  # (K, 3) metres, voxel centre -> object centre
    rot6d: torch.Tensor  # (K, 6)
    rotations: torch.Tensor  # (K, 3, 3)


class PoseHead(nn.Module):
    def __init__(self, config: ModelConfig, in_channels: int):
        super().__init__()
        c = config.pose_channels
        self.offset_unit = config.offset_unit
        self.project = nn.Linear(in_channels, c)
        self.stages = nn.ModuleList()
        for _ in range(config.pose_stages):
            self.stages.append(ResidualBlock(c, c, "selected", config.norm))
            self.stages.append(DualWindowBlock(c, num_heads=config.attn_heads, small_window=config.small_window,
                                               medium_window=config.medium_window, ffn_ratio=config.ffn_ratio,
                                               branches=tuple(config.window_branches)))
        self.translation = mlp(c, c, 3)
        self.rotation = mlp(c, c, 6)
        nn.init.zeros_(self.rotation[-1].weight)
        with torch.no_grad():
            self.rotation[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))

    def forward(self, x: SparseTensor) -> PoseOutput:
        x = x.replace_feature(torch.relu(self.project(x.features)))
        for stage in self.stages:
            x = stage(x)
        offsets = self.translation(x.features).float() * self.offset_unit
        rot6d = self.rotation(x.features).float()
        return PoseOutput(offsets, rot6d, rotation_from_6d(rot6d))
