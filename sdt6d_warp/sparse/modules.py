"""spconv-compatible sparse convolution layers over SparseTensor.

SubMConv3d, SparseConv3d and SparseInverseConv3d take spconv's arguments (in_channels,
out_channels, kernel_size, stride, padding, dilation, groups, bias, indice_key) and hold spconv's
parameters: `weight` in the KRSC layout [Cout, kD, kH, kW, Cin] and `bias` (Cout,), initialised
as spconv does, so a spconv state_dict loads with load_state_dict(strict=True). To compute what
the spconv model computed, load it with spconv_weights.load_spconv_state_dict(): spconv reads
the weight of a one-voxel kernel as a (Cin, Cout) matrix, which that function converts. spconv's
`algo` (ConvAlgo) is replaced by this engine's algorithm name (see functional.ALGORITHMS).

Kernel maps travel on SparseTensor.indice_dict under `indice_key`, as in spconv: a layer's output
carries a copy of its input's dict plus the map it built; submanifold layers with the same key
reuse one map; an inverse conv reads the map of the strided conv with its key and restores
that conv's input sites (rows, order and grid). SparseSequential applies modules that are not
sparse (BatchNorm1d, ReLU, ...) to .features, empty tensors included.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .functional import ALGORITHMS, sparse_conv
from .kernel_map import KernelMap, build_conv_map, build_subm_map, expand3
from .tensor import SparseTensor


class SparseModule(nn.Module):
    """Base of the modules that take and return a SparseTensor (SparseSequential passes it whole)."""


class _SparseConvNd(SparseModule):
    subm = False
    inverse = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, padding=0, dilation=1,
                 groups: int = 1, bias: bool = True, indice_key: str | None = None, algo: str | None = None,
                 device=None, dtype=None):
        super().__init__()
        if groups != 1:
            raise ValueError(f"groups must be 1 (as in spconv), got {groups}")
        if int(in_channels) <= 0 or int(out_channels) <= 0:
            raise ValueError(f"in_channels and out_channels must be positive, got {in_channels}, {out_channels}")
        if algo is not None and algo not in ALGORITHMS:
            raise ValueError(f"algo must be None or one of {ALGORITHMS}, got {algo!r}")
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = expand3(kernel_size, "kernel_size")
        self.stride = expand3(stride, "stride")
        self.padding = expand3(padding, "padding")
        self.dilation = expand3(dilation, "dilation")
        self.groups = 1
        self.indice_key = indice_key
        self.algo = algo
        factory = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.kernel_size, self.in_channels, **factory))
        if bias:
            self.bias = nn.Parameter(torch.empty(self.out_channels, **factory))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # spconv's kaiming_uniform_(a=sqrt(5)) on the KRSC layout: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        bound = 1.0 / math.sqrt(self.in_channels * math.prod(self.kernel_size))
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}"
        if self.padding != (0, 0, 0):
            s += f", padding={self.padding}"
        if self.dilation != (1, 1, 1):
            s += f", dilation={self.dilation}"
        if self.bias is None:
            s += ", bias=False"
        if self.indice_key is not None:
            s += f", indice_key={self.indice_key!r}"
        return s

    def _check_input(self, x) -> None:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: input has {x.features.shape[1]} channels, "
                             f"expected in_channels={self.in_channels}")

    def _cached_map(self, x: SparseTensor) -> KernelMap | None:
        if self.indice_key is None:
            return None
        return x.indice_dict.get(self.indice_key)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        indice_dict = dict(x.indice_dict)
        kmap, inverse = self._kernel_map(x, indice_dict)
        features = sparse_conv(x.features, self.weight, self.bias, kmap, inverse=inverse, algo=self.algo)
        if inverse:
            indices, shape = kmap.in_indices, kmap.in_spatial_shape
            voxel_size, origin = kmap.in_voxel_size, kmap.in_origin
        elif kmap.subm:
            indices, shape, voxel_size, origin = x.indices, x.spatial_shape, x.voxel_size, x.origin
        else:
            indices, shape = kmap.out_indices, kmap.out_spatial_shape
            voxel_size, origin = _coarse_frame(x.voxel_size, x.origin, kmap)
        # the sites come from the checked input or from the map built over it
        return SparseTensor(features, indices, shape, x.batch_size, indice_dict, voxel_size, origin,
                            check_indices=False)


def _coarse_frame(voxel_size, origin, kmap: KernelMap):
    """Grid of a strided conv's output: voxels stride x larger, centred on their receptive fields."""
    if voxel_size is None or len(set(kmap.stride)) != 1:
        return None, None
    new_size = voxel_size * kmap.stride[0]
    if origin is None:
        return new_size, None
    shift = [(-p + (k - 1) * d / 2 + 0.5 - 0.5 * s) * voxel_size
             for k, s, p, d in zip(kmap.kernel_size, kmap.stride, kmap.padding, kmap.dilation)]
    if isinstance(origin, torch.Tensor):
        return new_size, origin + torch.tensor(shift, dtype=origin.dtype, device=origin.device)
    if isinstance(origin, (tuple, list)):
        return new_size, type(origin)(o + s for o, s in zip(origin, shift))
    return new_size, origin + np.asarray(shift)


class SubMConv3d(_SparseConvNd):
    """Submanifold conv: output sites = input sites; odd kernels; padding is (k // 2) * dilation
    whatever `padding` says (as spconv)."""
    subm = True

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, padding=0, dilation=1, groups=1,
                 bias=True, indice_key=None, algo=None, device=None, dtype=None):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, dilation, groups, bias,
                         indice_key, algo, device, dtype)
        if self.stride != (1, 1, 1):
            raise ValueError(f"SubMConv3d needs stride 1, got {self.stride}")
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"SubMConv3d needs odd kernel sizes (as spconv), got {self.kernel_size}")

    def _kernel_map(self, x: SparseTensor, indice_dict: dict):
        kmap = self._cached_map(x)
        if kmap is not None:
            if not isinstance(kmap, KernelMap) or not kmap.subm:
                raise ValueError(f"indice_key {self.indice_key!r} holds a strided conv's map; a submanifold "
                                 "layer can only share a key with submanifold layers")
            if not kmap.same_conv(self.kernel_size, (1, 1, 1), kmap.padding, self.dilation):
                raise ValueError(f"indice_key {self.indice_key!r} was built with kernel_size={kmap.kernel_size}, "
                                 f"dilation={kmap.dilation}; this layer has {self.kernel_size}, {self.dilation}")
            if kmap.num_in != len(x) or list(kmap.in_spatial_shape) != list(x.spatial_shape):
                raise ValueError(f"indice_key {self.indice_key!r}: cached map covers {kmap.num_in} sites on "
                                 f"{kmap.in_spatial_shape}, input has {len(x)} on {x.spatial_shape}")
            return kmap, False
        kmap = build_subm_map(x.indices, x.spatial_shape, x.batch_size, self.kernel_size, self.dilation)
        if self.indice_key is not None:
            indice_dict[self.indice_key] = kmap
        return kmap, False


class SparseConv3d(_SparseConvNd):
    """Regular (strided) sparse conv with spconv's output sites and output grid."""

    def _kernel_map(self, x: SparseTensor, indice_dict: dict):
        if self._cached_map(x) is not None:
            raise ValueError(f"indice_key {self.indice_key!r} already exists in this SparseTensor; a strided "
                             "conv builds its own map under a fresh key (as spconv)")
        kmap = build_conv_map(x.indices, x.spatial_shape, x.batch_size, self.kernel_size, self.stride,
                              self.padding, self.dilation)
        kmap.in_voxel_size, kmap.in_origin = x.voxel_size, x.origin
        if self.indice_key is not None:
            indice_dict[self.indice_key] = kmap
        return kmap, False


class SparseInverseConv3d(_SparseConvNd):
    """Inverse of the SparseConv3d with the same indice_key: its input sites back, in order."""
    inverse = True

    def __init__(self, in_channels, out_channels, kernel_size, indice_key, bias=True, algo=None, device=None,
                 dtype=None):
        if indice_key is None:
            raise ValueError("SparseInverseConv3d needs the indice_key of the SparseConv3d it inverts")
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, 1, 1, bias, indice_key, algo, device, dtype)

    def _kernel_map(self, x: SparseTensor, indice_dict: dict):
        kmap = self._cached_map(x)
        if kmap is None:
            raise ValueError(f"SparseInverseConv3d: no kernel map under indice_key {self.indice_key!r}; "
                             f"available keys: {sorted(map(str, x.indice_dict))}")
        if not isinstance(kmap, KernelMap) or kmap.subm:
            raise ValueError(f"indice_key {self.indice_key!r} holds a submanifold map; an inverse conv needs "
                             "the map of a strided SparseConv3d")
        if kmap.kernel_size != self.kernel_size:
            raise ValueError(f"SparseInverseConv3d kernel_size {self.kernel_size} differs from the kernel_size "
                             f"{kmap.kernel_size} of the conv under indice_key {self.indice_key!r}")
        if kmap.num_out != len(x):
            raise ValueError(f"SparseInverseConv3d: input has {len(x)} sites, the conv under indice_key "
                             f"{self.indice_key!r} produced {kmap.num_out}")
        return kmap, True


class SparseSequential(SparseModule):
    """Sequential container: sparse modules get the SparseTensor, others its .features."""

    def __init__(self, *args, **kwargs):
        super().__init__()
        if len(args) == 1 and isinstance(args[0], dict):
            for name, module in args[0].items():
                self.add_module(name, module)
        else:
            for i, module in enumerate(args):
                self.add_module(str(i), module)
        for name, module in kwargs.items():
            if name in self._modules:
                raise ValueError(f"SparseSequential: module name {name!r} given twice")
            self.add_module(name, module)

    def __getitem__(self, idx: int) -> nn.Module:
        mods = list(self._modules.values())
        if not -len(mods) <= idx < len(mods):
            raise IndexError(f"index {idx} is out of range for {len(mods)} modules")
        return mods[idx]

    def __len__(self) -> int:
        return len(self._modules)

    def forward(self, x):
        # Every module runs, also on an empty tensor (thresholding and top-K can select nothing):
        # torch's layers take (0, C) features, so the channel count stays right through the chain
        # (BatchNorm leaves its running statistics alone on an empty batch).
        for module in self._modules.values():
            if isinstance(module, SparseModule) or not isinstance(x, SparseTensor):
                x = module(x)
            else:
                x = x.replace_feature(module(x.features))
        return x
