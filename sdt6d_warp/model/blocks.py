"""Residual submanifold blocks and small feature-wise helpers shared by every stage of the network.

`ResidualBlock` is the basic unit of the stem, the RoI U-Net, the objectness trunk and the pose
head: two 3x3x3 SubMConv3d with a norm and ReLU, plus an identity (or 1x1 linear) skip, as in
spconv's and SECOND's sparse ResNet blocks. Blocks that run on the same voxel set share one
`indice_key`, so the kernel map is built once per set. Norms act on the (N, C) feature rows;
`make_norm` gives BatchNorm1d (the sparse-CNN habit) or LayerNorm, and both pass empty inputs
(N = 0) through untouched, since thresholds and top-K can leave a scene without voxels.
"""
from __future__ import annotations

import torch
from torch import nn

from ..sparse.modules import SparseModule, SubMConv3d
from ..sparse.tensor import SparseTensor


class _RowNorm(nn.Module):
    """A norm over feature rows. An empty (0, C) input gets the affine part only: BatchNorm
    would otherwise fold a NaN mean of no rows into its running statistics, and applying the
    affine keeps weight and bias in the graph (zero gradients, as DDP expects of every parameter)."""

    def __init__(self, norm: nn.Module):
        super().__init__()
        self.norm = norm

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.shape[0] == 0:
            return features * self.norm.weight + self.norm.bias
        return self.norm(features)


def make_norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return _RowNorm(nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01))
    if kind == "layer":
        return _RowNorm(nn.LayerNorm(channels))
    raise ValueError(f"norm must be 'batch' or 'layer', got {kind!r}")


class ResidualBlock(SparseModule):
    """out = relu(norm(conv(relu(norm(conv(x))))) + skip(x)); same sites as x."""

    def __init__(self, in_channels: int, out_channels: int, indice_key: str, norm: str = "batch"):
        super().__init__()
        self.conv1 = SubMConv3d(in_channels, out_channels, 3, bias=False, indice_key=indice_key)
        self.norm1 = make_norm(norm, out_channels)
        self.conv2 = SubMConv3d(out_channels, out_channels, 3, bias=False, indice_key=indice_key)
        self.norm2 = make_norm(norm, out_channels)
        self.skip = nn.Identity() if in_channels == out_channels else nn.Linear(in_channels, out_channels, bias=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv1(x)
        y = y.replace_feature(torch.relu(self.norm1(y.features)))
        y = self.conv2(y)
        out = self.norm2(y.features) + self.skip(x.features)
        return y.replace_feature(torch.relu(out))


class ConvNormAct(SparseModule):
    """A sparse conv (strided, inverse or submanifold) followed by norm and ReLU."""

    def __init__(self, conv: SparseModule, channels: int, norm: str = "batch"):
        super().__init__()
        self.conv = conv
        self.norm = make_norm(norm, channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv(x)
        return y.replace_feature(torch.relu(self.norm(y.features)))


def residual_stack(in_channels: int, out_channels: int, count: int, indice_key: str, norm: str) -> nn.ModuleList:
    """`count` residual blocks, the first mapping in_channels -> out_channels."""
    return nn.ModuleList(ResidualBlock(in_channels if i == 0 else out_channels, out_channels, indice_key, norm)
                         for i in range(count))


def run_stack(blocks: nn.ModuleList, x: SparseTensor) -> SparseTensor:
    for block in blocks:
        x = block(x)
    return x


def mlp(in_channels: int, hidden: int, out_channels: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear, applied to feature rows."""
    return nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_channels))


def subset(x: SparseTensor, rows: torch.Tensor, features: torch.Tensor | None = None) -> SparseTensor:
    """The voxels `rows` of x (same grid and frame, a fresh kernel-map cache), with x's features
    at those rows or the given ones."""
    feats = x.features[rows] if features is None else features
    return SparseTensor(feats, x.indices[rows], x.spatial_shape, x.batch_size, voxel_size=x.voxel_size,
                        origin=x.origin, check_indices=False)  # rows of a valid tensor
