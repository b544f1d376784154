"""Sparse voxel engine (paper Sec. 3.3-3.6): every network stage runs on a SparseTensor.

Layers follow torchsparse's layering and spconv's API:
  tensor.py      SparseTensor (spconv's SparseConvTensor convention) with its kernel-map cache
  kernel_map.py  submanifold / strided / inverse kernel maps over the Warp voxel hash table
  functional.py  sparse convolution as torch.autograd.Function (hand-written backward)
  modules.py     SubMConv3d, SparseConv3d, SparseInverseConv3d, SparseSequential (KRSC weights)
  spconv_weights.py  load_spconv_state_dict / spconv_state_dict (spconv's 1x1 weight reading)
  ops.py         voxelize, coarsen, lift, window partitioning for attention
  nearest_surface (from sdt6d_warp.nearest) the batched nearest-model-point query for targets
The Warp kernels behind them are sdt6d_warp.kernels.<op>. Names are imported lazily so that
importing one layer does not compile or import the others.
"""
import importlib

_EXPORTS = {
    "SparseTensor": ".tensor",
    "SubMConv3d": ".modules",
    "SparseConv3d": ".modules",
    "SparseInverseConv3d": ".modules",
    "SparseSequential": ".modules",
    "load_spconv_state_dict": ".spconv_weights",
    "spconv_state_dict": ".spconv_weights",
    "voxelize": ".ops",
    "coarsen": ".ops",
    "lift": ".ops",
    "window_partition": ".ops",
    "WindowPartition": ".ops",
    "lift_features": ".ops",
    "voxel_centers": ".ops",
    "nearest_surface": "sdt6d_warp.nearest",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sdt6d_warp.sparse' has no attribute {name!r}")
    module = _EXPORTS[name]
    mod = importlib.import_module(module, __name__) if module.startswith(".") else importlib.import_module(module)
    return getattr(mod, name)
