"""Sparse voxel engine: SparseTensor, kernel maps, sparse convolution (torch autograd over Warp)."""
from .tensor import SparseTensor

__all__ = ["SparseTensor"]
