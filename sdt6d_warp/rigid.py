"""The one validator of rigid transforms (extrinsics, poses, ICP initialisations).

Every wrapper that takes a 4x4 rigid transform (SparseTSDF's world->camera extrinsics,
nearest_surface's and batched_icp's poses, the MV-YCB reader's converted Blender poses) checks it
here, with one tolerance, so that a transform accepted by one part of the library is accepted by
all. numpy only: no torch import, so sdt6d_warp.tsdf stays usable without torch.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from . import _arrays

# Largest entry of |R^T R - I| and of the bottom row's deviation from [0, 0, 0, 1]. Poses stored
# as float32 (or as BOP's 9 printed decimals) are orthonormal to about 1e-6; 1e-4 admits them
# and still refuses a scaled or sheared matrix.
RIGID_ATOL = 1e-4


def check_rigid(T: Any, name: str, stack: bool = False, count: int | None = None,
                error: type[Exception] = ValueError) -> np.ndarray:
    """Validate one (4, 4) transform, or with `stack` a (B, 4, 4) stack of them (count: the B
    expected), and return it as float64 numpy. Raises `error` (a ValueError by default) naming
    the argument, and in a stack the first bad index, with what was found."""
    T = np.asarray(_arrays.to_numpy(T), dtype=np.float64)
    single = not stack
    if single and T.shape != (4, 4):
        raise error(f"{name} must be a 4x4 transform, got shape {T.shape}")
    if stack and (T.ndim != 3 or T.shape[1:] != (4, 4) or (count is not None and T.shape[0] != count)):
        raise error(f"{name} must have shape ({count if count is not None else 'B'}, 4, 4), got {T.shape}")
    stack = T[None] if single else T
    if not np.isfinite(stack).all():
        raise error(f"{name} contains non-finite values")
    if len(stack) == 0:
        return T
    R = stack[:, :3, :3]
    orth = np.abs(np.einsum("bji,bjk->bik", R, R) - np.eye(3)).max(axis=(1, 2))
    row = np.abs(stack[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    det = np.linalg.det(R)
    bad = np.flatnonzero((orth > RIGID_ATOL) | (row > RIGID_ATOL) | ~(det > 0))
    if len(bad):
        i = int(bad[0])
        label = name if single else f"{name}[{i}]"
        raise error(
            f"{label} must be a rigid transform (orthonormal rotation with det +1, bottom row [0, 0, 0, 1], "
            f"to {RIGID_ATOL:g}); got |R^T R - I| = {orth[i]:.3g}, det R = {det[i]:.4g}, "
            f"bottom row {stack[i, 3].tolist()}"
        )
    return T
