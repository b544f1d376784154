"""The paper's vanilla representation: back-projected depth points in the world frame, the
union over views, optionally averaged per voxel. Same view conventions as SparseTSDF."""
from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from .. import _arrays
from ..hashmap import COORD_MAX, COORD_MIN, VoxelHashTable
from .views import ViewBatch, first_array, load_views, scan_total


def backproject(depth: Any, K: Any, T_w2c: Any, depth_scale: float | None = 1000.0,
                depth_min: float = 0.0, depth_max: float = 3.0, mask: Any = None, voxel_size: float | None = None,
                device: Any = None):
    """World points (N, 3) of the valid pixels of one depth image, in pixel order (row-major),
    optionally averaged per voxel of `voxel_size` metres. Same conventions as SparseTSDF."""
    return _points(depth, K, T_w2c, depth_scale, depth_min, depth_max, mask, voxel_size, device, single=True)


def fuse_point_cloud(depths: Any, Ks: Any, Ts: Any, depth_scale: float | None = 1000.0,
                     depth_min: float = 0.0, depth_max: float = 3.0, masks: Any = None, voxel_size: float | None = None,
                     device: Any = None):
    """The paper's fused point cloud P: the union over views of the back-projected points
    (view by view, pixel order), or with `voxel_size` the mean point of each occupied voxel of
    that size (order unspecified on CUDA). depths / Ks / Ts as SparseTSDF.integrate_views."""
    return _points(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, voxel_size, device, single=False)


def _points(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, voxel_size, device, single: bool):
    from ..kernels import tsdf_points as _p

    first = first_array(depths)
    kind = _arrays.array_kind(first)
    if device is None:
        device = _arrays.device_of(first)
    device = _arrays.normalize_device(device)
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive number of metres or None, got {voxel_size}")
    views = ViewBatch(device)
    inputs = [first] + ([first_array(masks)] if masks is not None else [])
    with _arrays.torch_stream(device, *inputs):
        load_views(views, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, 1, single)
        n = views.num_pixels
        counts = wp.empty(n, dtype=wp.int32, device=device)
        offsets = wp.empty(n, dtype=wp.int32, device=device)
        wp.launch(_p.count_valid, dim=n, inputs=[views.depth], outputs=[counts])
        m = scan_total(counts, offsets)
        points = wp.empty(m, dtype=wp.vec3, device=device)
        if m:
            wp.launch(_p.fill_points, dim=n,
                      inputs=[views.depth, views.pixel_offsets, views.widths, views.K_inv, views.R_c2w,
                              views.centre, views.num_views, offsets],
                      outputs=[points])
        if voxel_size is not None and m:
            points = _voxel_mean(points, float(voxel_size), device)
    return _arrays.from_warp(points, kind)


def _voxel_mean(points: wp.array, voxel_size: float, device: str) -> wp.array:
    from ..kernels import tsdf_points as _p

    m = points.shape[0]
    keys = wp.empty(m, dtype=wp.uint64, device=device)
    errors = wp.zeros(1, dtype=wp.int32, device=device)
    wp.launch(_p.voxel_keys, dim=m, inputs=[points, voxel_size], outputs=[keys, errors])
    if int(errors.numpy()[0]):
        raise ValueError(f"{int(errors.numpy()[0])} points fall outside the voxel grid's coordinate range "
                         f"({COORD_MIN}..{COORD_MAX} voxels of {voxel_size:g} m per axis)")
    table = VoxelHashTable(m, device=device)
    table.insert_keys(keys)
    index = table.lookup_keys(keys)
    k = len(table)
    sums = wp.zeros(k, dtype=wp.vec3, device=device)
    counts = wp.zeros(k, dtype=wp.int32, device=device)
    wp.launch(_p.accumulate_voxels, dim=m, inputs=[points, index], outputs=[sums, counts])
    means = wp.empty(k, dtype=wp.vec3, device=device)
    wp.launch(_p.mean_voxels, dim=k, inputs=[sums, counts], outputs=[means])
    return means
