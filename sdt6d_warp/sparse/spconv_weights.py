"""State dicts between spconv 2.x models and this engine's layers, computing the same function.

The parameter names, shapes and the KRSC layout [Cout, kD, kH, kW, Cin] are spconv's, so a
spconv state_dict loads into the matching layers here with load_state_dict(strict=True), and for
every kernel larger than 1x1x1 the loaded layer computes what it computed in spconv. Kernels of
one voxel are the exception: spconv 2.3 runs them as one matrix product that reads the weight's
memory as a (Cin, Cout) matrix (`weight.view(in_channels, out_channels)`, spconv/pytorch/conv.py),
not as the [Cout, Cin] slice of the KRSC tensor that its own larger kernels and a dense conv3d
use. Loaded as-is, the same numbers then compute another convolution. spconv takes that path for
a submanifold or inverse layer of kernel volume 1 and for a regular one of kernel volume 1 and
stride 1.

load_spconv_state_dict() converts those weights on the way in, spconv_state_dict() on the way
out; both leave every other entry as it is.
"""
from __future__ import annotations

import math
from collections import OrderedDict

import torch
from torch import nn

from .modules import _SparseConvNd


def _spconv_reads_as_matrix(layer: _SparseConvNd) -> bool:
    """Whether spconv runs this layer as features @ weight.view(Cin, Cout) (its conv1x1 path)."""
    if math.prod(layer.kernel_size) != 1:
        return False
    return layer.subm or layer.inverse or math.prod(layer.stride) == 1


def _one_by_one_layers(module: nn.Module):
    for name, layer in module.named_modules():
        if isinstance(layer, _SparseConvNd) and _spconv_reads_as_matrix(layer):
            yield (name + "." if name else "") + "weight", layer


def load_spconv_state_dict(module: nn.Module, state_dict, strict: bool = True):
    """Load a state_dict saved from spconv modules so that `module` computes what spconv computed.

    The weights of one-voxel kernels are re-laid out (spconv's (Cin, Cout) reading of the KRSC
    memory becomes this engine's [Cout, 1, 1, 1, Cin]); everything else loads unchanged. Returns
    what module.load_state_dict returns (missing and unexpected keys)."""
    converted = OrderedDict(state_dict)
    metadata = getattr(state_dict, "_metadata", None)
    if metadata is not None:  # load_state_dict reads the layers' versions from it
        converted._metadata = metadata
    for key, layer in _one_by_one_layers(module):
        if key not in converted:
            continue  # load_state_dict reports it under strict
        w = converted[key]
        expected = (layer.out_channels, 1, 1, 1, layer.in_channels)
        if tuple(w.shape) != expected:
            raise ValueError(f"state_dict[{key!r}] has shape {tuple(w.shape)}, expected {expected} (spconv's KRSC)")
        matrix = w.reshape(layer.in_channels, layer.out_channels)  # what spconv multiplies by
        converted[key] = matrix.t().reshape(expected).contiguous()
    return module.load_state_dict(converted, strict=strict)


def spconv_state_dict(module: nn.Module) -> dict:
    """module.state_dict() laid out for spconv: loaded into the matching spconv modules it
    computes what `module` computes here (the inverse of load_spconv_state_dict)."""
    state = module.state_dict()
    for key, layer in _one_by_one_layers(module):
        w = state[key]
        state[key] = w.reshape(layer.out_channels, layer.in_channels).t().reshape(w.shape).contiguous()
    return state
