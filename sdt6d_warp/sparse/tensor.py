"""SparseTensor: the sparse voxel set every network stage consumes and produces.

Follows spconv's SparseConvTensor convention: `indices` is (N, 4) int32 [batch, x, y, z] with
non-negative integer sites on this tensor's own grid of `spatial_shape` (X, Y, Z); each layer's
output lives on its own grid. `features` is (N, C). Kernel maps built by convolutions are cached
in `indice_dict` under the layer's `indice_key`; tensors derived with replace_feature() share
the dict, and a convolution's output carries a copy of its input's dict plus the map it built
(as in spconv, so parallel branches do not see each other's keys). Layers sharing a key thus
reuse one map and an inverse convolution finds the map of the strided convolution it undoes.

Construction checks that every site lies on the grid (batch in 0..batch_size-1, each coordinate
in 0..spatial_shape-1), so that a bad index fails where it was made rather than at the first
convolution. The check is one min/max over the indices and one host read (a device sync on
CUDA); `check_indices=False` skips it where the indices are known good (the library's own
layers pass it for the sites they derive from checked ones).
"""
from __future__ import annotations

from typing import Any

import torch


class SparseTensor:
    def __init__(
        self,
        features: torch.Tensor,
        indices: torch.Tensor,
        spatial_shape,
        batch_size: int,
        indice_dict: dict | None = None,
        voxel_size: float | None = None,
        origin: Any = None,
        check_indices: bool = True,
    ):
        if features.dim() != 2:
            raise ValueError(f"features must be (N, C), got shape {tuple(features.shape)}")
        if indices.dim() != 2 or indices.shape[1] != 4:
            raise ValueError(f"indices must be (N, 4) [batch, x, y, z], got shape {tuple(indices.shape)}")
        if indices.shape[0] != features.shape[0]:
            raise ValueError(f"features ({features.shape[0]} rows) and indices ({indices.shape[0]} rows) differ in length")
        if indices.dtype != torch.int32:
            raise ValueError(f"indices must be int32, got {indices.dtype}")
        if indices.device != features.device:
            raise ValueError(f"features on {features.device} but indices on {indices.device}")
        spatial_shape = [int(s) for s in spatial_shape]
        if len(spatial_shape) != 3 or min(spatial_shape) <= 0:
            raise ValueError(f"spatial_shape must be three positive ints, got {spatial_shape}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size}")
        if check_indices:
            check_sites(indices, spatial_shape, int(batch_size))
        self.features = features
        self.indices = indices
        self.spatial_shape = spatial_shape
        self.batch_size = int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict
        # metric frame of the grid: site v has its centre at origin + (v + 0.5) * voxel_size
        self.voxel_size = voxel_size
        self.origin = origin

    @property
    def device(self) -> torch.device:
        return self.features.device

    def __len__(self) -> int:
        return self.features.shape[0]

    def replace_feature(self, features: torch.Tensor) -> "SparseTensor":
        """Same sites and map cache, new features (N, C')."""
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(f"replace_feature: expected {self.features.shape[0]} rows, got {features.shape[0]}")
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict,
                            self.voxel_size, self.origin, check_indices=False)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """Dense (B, C, X, Y, Z) tensor (or (B, X, Y, Z, C)); for tests and debugging."""
        b, x, y, z = self.indices.long().unbind(1)
        c = self.features.shape[1]
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, c))
        out[b, x, y, z] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous() if channels_first else out

    def __repr__(self) -> str:
        return (f"SparseTensor(N={len(self)}, C={self.features.shape[1]}, spatial_shape={self.spatial_shape}, "
                f"batch_size={self.batch_size}, maps={sorted(map(str, self.indice_dict))})")


def check_sites(indices: torch.Tensor, spatial_shape, batch_size: int) -> None:
    """Raise ValueError unless every row [b, x, y, z] of `indices` has 0 <= b < batch_size and
    0 <= x, y, z < spatial_shape (one min/max reduction and one host read)."""
    if indices.shape[0] == 0:
        return
    lo, hi = torch.stack([indices.amin(0), indices.amax(0)]).tolist()
    limits = [int(batch_size), *spatial_shape]
    if min(lo) < 0 or any(h >= n for h, n in zip(hi, limits)):
        got = ", ".join(f"{name} {a}..{b}" for name, a, b in zip(("batch", "x", "y", "z"), lo, hi))
        raise ValueError(f"indices: sites must lie in batch 0..{batch_size - 1} and x, y, z in "
                         f"0..{spatial_shape[0] - 1}, 0..{spatial_shape[1] - 1}, 0..{spatial_shape[2] - 1} "
                         f"(spatial_shape {list(spatial_shape)}); got {got} "
                         "(pass check_indices=False to skip this check)")
