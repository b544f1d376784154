"""DBSCAN on the translation votes (SDT-6D's clustering of per-voxel object-centre votes into
instances, paper Sec. 3.6), in Warp on CPU and CUDA.

    labels = dbscan(points, eps, min_samples, batch=None)

Semantics are scikit-learn's DBSCAN (the paper used Open3D's, which agrees on core points):
a point is a neighbour of another when their distance is <= eps, a point is core when at least
min_samples points (itself included) are its neighbours, clusters are the connected components
of core points under the neighbour relation, and a non-core point within eps of a core point is
a border point of that cluster; all others are noise (-1). Where a border point touches several
clusters (scikit-learn then picks by its visiting order) it joins the cluster of its nearest
core neighbour. Clusters are numbered 0..K-1 by their smallest core point index, which is
scikit-learn's numbering, so core points get exactly scikit-learn's labels. With `batch` (N,),
points of different samples never share a cluster (labels are still global 0..K-1).

Pipeline (kernels/dbscan.py): cell keys -> radix sort -> cell ids and hash table -> core flags
-> union-find over cells -> border assignment -> relabelling by a prefix sum. Two host reads per
call (the number of cells, and the hash table's overflow check); everything else stays on the
device. Labels come back as int32, the kind of `points`.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from . import _arrays
from .hashmap import COORD_MAX, MAX_BATCH, VoxelHashTable
from .kernels import dbscan as K
from .nearest import as_points

_INT_MAX = 2**31 - 1
# the neighbour search looks this many cells beyond a point's cell (kernels/dbscan.py), and those
# cells must still pack into a hash key; cells count from the points' lower bound, so from 0
_SEARCH_CELLS = 2
# A cell's diagonal must not exceed eps, with room for float32 rounding of the cell assignment.
_CELL_SHRINK = 1.0 - 1e-4


def dbscan(points: Any, eps: float, min_samples: int, batch: Any = None) -> Any:
    """Labels (N,) int32 of DBSCAN over points (N, 3); -1 marks noise. See the module docstring."""
    eps = float(eps)
    if not (eps > 0) or math.isinf(eps):
        raise ValueError(f"eps must be a positive finite distance, got {eps}")
    if int(min_samples) != min_samples or int(min_samples) < 1:
        raise ValueError(f"min_samples must be a positive integer, got {min_samples}")
    min_samples = int(min_samples)
    kind = _arrays.array_kind(points)
    device = _arrays.normalize_device(_arrays.common_device(points, batch, name="points and batch"))
    pts = as_points(points, device, "points")
    n = pts.shape[0]
    has_batch = batch is not None
    if has_batch:
        bat = _arrays.to_warp(batch, wp.int32, device, "batch", shape=(n,))
    else:
        bat = wp.zeros(1, dtype=wp.int32, device=device)
    if n == 0:
        return _arrays.from_warp(wp.empty(0, dtype=wp.int32, device=device), kind)
    side = eps / math.sqrt(3.0) * _CELL_SHRINK
    side32 = float(np.float32(side))
    inv_side = float(np.float32(1.0 / side32))
    eps2 = float(np.float32(eps) * np.float32(eps))

    with _arrays.torch_stream(device, points, batch):
        lower = wp.full(3, value=math.inf, dtype=float)
        errors = wp.zeros(3, dtype=wp.int32)  # bad range, non-finite points, number of cells
        wp.launch(K.lower_bound_kernel, dim=n, inputs=[pts], outputs=[lower, errors])
        keys = wp.empty(2 * n, dtype=wp.uint64)
        order = wp.empty(2 * n, dtype=wp.int32)
        wp.launch(K.cell_keys_kernel, dim=n, inputs=[pts, bat, int(has_batch), lower, inv_side],
                  outputs=[keys, order, errors])
        wp.utils.radix_sort_pairs(keys, order, n)
        heads = wp.empty(n, dtype=wp.int32)
        wp.launch(K.cell_heads_kernel, dim=n, inputs=[keys], outputs=[heads])
        cell_scan = wp.empty(n, dtype=wp.int32)
        wp.utils.array_scan(heads, cell_scan, inclusive=True)
        wp.copy(errors, cell_scan, dest_offset=2, src_offset=n - 1, count=1)
        bad_range, bad_points, num_cells = (int(v) for v in errors.numpy())
        if bad_points:
            raise ValueError(f"points: {bad_points} points with non-finite coordinates")
        if bad_range:
            raise ValueError(
                f"points/batch: {bad_range} points outside the range DBSCAN can index (batch ids "
                f"0..{MAX_BATCH}, extent up to {(COORD_MAX - _SEARCH_CELLS) * side:.4g} per axis for eps={eps:g})"
            )
        if num_cells * 125 >= 2**31:
            raise ValueError(f"points: {num_cells} occupied cells exceed what one DBSCAN launch can index")
        sorted_points = wp.empty(n, dtype=wp.vec3)
        sorted_batch = wp.empty(n, dtype=wp.int32)
        cell_of = wp.empty(n, dtype=wp.int32)
        cell_start = wp.full(num_cells + 1, value=n, dtype=wp.int32)
        cell_keys = wp.empty(num_cells, dtype=wp.uint64)
        wp.launch(K.cell_fill_kernel, dim=n, inputs=[pts, keys, order, cell_scan, bat, int(has_batch)],
                  outputs=[sorted_points, sorted_batch, cell_of, cell_start, cell_keys])
        table = VoxelHashTable(num_cells, device=device)
        cell_ids = wp.array(np.arange(num_cells, dtype=np.int32), dtype=wp.int32)
        table.insert_keys_with_values(cell_keys, cell_ids)
        grid = K.CellGrid()
        grid.sorted_points, grid.sorted_batch, grid.order = sorted_points, sorted_batch, order
        grid.cell_of, grid.cell_start, grid.cell_keys = cell_of, cell_start, cell_keys
        grid.table_keys, grid.table_values = table.table_keys, table.table_values
        grid.lower = wp.vec3(*(float(v) for v in lower.numpy()))
        grid.inv_side, grid.side, grid.eps2 = inv_side, side32, eps2

        core = wp.empty(n, dtype=wp.int32)
        wp.launch(K.core_kernel, dim=n, inputs=[grid, min_samples], outputs=[core])
        cell_has_core = wp.zeros(num_cells, dtype=wp.int32)
        wp.launch(K.cell_core_kernel, dim=n, inputs=[core, cell_of], outputs=[cell_has_core])
        parent = wp.empty(num_cells, dtype=wp.int32)
        wp.launch(K.init_parent_kernel, dim=num_cells, outputs=[parent])
        wp.launch(K.union_kernel, dim=num_cells * 125, inputs=[grid, core, cell_has_core], outputs=[parent])
        root = wp.empty(num_cells, dtype=wp.int32)
        wp.launch(K.flatten_kernel, dim=num_cells, inputs=[parent], outputs=[root])
        point_root = wp.empty(n, dtype=wp.int32)
        wp.launch(K.border_kernel, dim=n, inputs=[grid, core, cell_has_core, root], outputs=[point_root])
        root_min = wp.full(num_cells, value=_INT_MAX, dtype=wp.int32)
        wp.launch(K.root_min_kernel, dim=n, inputs=[order, core, point_root], outputs=[root_min])
        cluster_heads = wp.zeros(n, dtype=wp.int32)
        wp.launch(K.cluster_heads_kernel, dim=n, inputs=[order, core, point_root, root_min], outputs=[cluster_heads])
        head_scan = wp.empty(n, dtype=wp.int32)
        wp.utils.array_scan(cluster_heads, head_scan, inclusive=True)
        labels = wp.empty(n, dtype=wp.int32)
        wp.launch(K.labels_kernel, dim=n, inputs=[order, point_root, root_min, head_scan], outputs=[labels])
    return _arrays.from_warp(labels, kind)
