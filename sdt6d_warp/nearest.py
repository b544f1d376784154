"""Nearest-point queries over grouped point clouds: the index, the grouped query, normals, and
the batched nearest-surface query of the training targets.

`PointGridIndex` (kernels/nearest.py) indexes a point set split into groups, e.g. the canonical
model clouds (group = model id), once; the same index then answers queries for any pose of any
instance of those models, because queries are mapped into the model frame instead of moving the
clouds. sdt6d_warp.icp searches it inside its iteration kernel; `nearest_surface` searches it for
every voxel of a scene; `estimate_normals` uses it for PCA normals.

`nearest_surface(query_points, model_points, model_batch, poses, ...)` answers, for each query
(a voxel centre in the scene), which point of which posed model instance is nearest, and how
far. SDT-6D needs this for its targets: the RoI heatmap target exp(-d^2 / sigma_b^2) and the
per-voxel object assignment of the pose head's votes (paper Sec. 3.4, 3.6). Such targets are
only non-zero near a surface, so the query takes `max_distance`: points farther than that are
not searched for, and a query with nothing within max_distance (inclusive) gets index -1,
instance -1 and distance inf. Queries must be finite (a NaN query raises, as a NaN model point
does). A bounded radius is also what keeps the query fast: the search
stops at the radius instead of crossing the scene. Poses are model -> world (rigid).

Arrays in follow sdt6d_warp._arrays (numpy, Warp or torch; the device follows the inputs) and
come back as the kind of `query_points`. Index outputs are int32.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from . import _arrays
from .kernels import nearest as K
from .rigid import check_rigid

_INT_MAX = 2**31 - 1


class PointGridIndex:
    """A grouped uniform-grid index over `points` (N, 3) with `groups` (N,) in [0, num_groups).

    cells_per_point sets the grid resolution: each group's bounding box is divided into about
    cells_per_point * (its point count) cells (1 gives a few points per occupied cell on a
    surface cloud); min_cell_size bounds the cell edge from below (metres).
    """

    def __init__(self, points: Any, groups: Any, num_groups: int, device: str | None = None,
                 cells_per_point: float = 1.0, min_cell_size: float = 0.0,
                 names: tuple[str, str] = ("points", "groups")):
        _arrays.init_warp()
        if device is None:
            device = _arrays.common_device(points, groups, name=f"{names[0]} and {names[1]}")
        self.device = _arrays.normalize_device(device)
        if int(num_groups) < 1:
            raise ValueError(f"num_groups must be at least 1, got {num_groups}")
        if not cells_per_point > 0:
            raise ValueError(f"cells_per_point must be positive, got {cells_per_point}")
        self.num_groups = int(num_groups)
        pts = as_points(points, self.device, names[0])
        n = pts.shape[0]
        grp = _arrays.to_warp(groups, wp.int32, self.device, names[1], shape=(n,))
        self.num_points = n
        self.source_points = pts
        self.source_groups = grp
        G = self.num_groups
        dev = self.device
        with _arrays.torch_stream(dev, points, groups):
            lower = wp.full((G, 3), value=math.inf, dtype=float)
            upper = wp.full((G, 3), value=-math.inf, dtype=float)
            self.group_count = wp.zeros(G, dtype=wp.int32)
            info = wp.zeros(3, dtype=wp.int32)  # bad group ids, non-finite points, total cells
            if n:
                wp.launch(K.group_bounds_kernel, dim=n, inputs=[pts, grp, G],
                          outputs=[lower, upper, self.group_count, info])
            origin = wp.empty(G, dtype=wp.vec3)
            group_extent = wp.empty(G, dtype=wp.vec3)
            dims = wp.empty(G, dtype=wp.vec3i)
            cell_size = wp.empty(G, dtype=float)
            group_cells = wp.empty(G, dtype=wp.int32)
            wp.launch(K.group_layout_kernel, dim=G,
                      inputs=[lower, upper, self.group_count, float(cells_per_point), float(min_cell_size)],
                      outputs=[origin, group_extent, dims, cell_size, group_cells])
            cell_offset = wp.empty(G, dtype=wp.int32)
            wp.utils.array_scan(group_cells, cell_offset, inclusive=False)
            wp.launch(K.scan_total_kernel, dim=1, inputs=[group_cells, cell_offset], outputs=[info, 2])
            self.group_start = wp.empty(G, dtype=wp.int32)
            wp.utils.array_scan(self.group_count, self.group_start, inclusive=False)
            bad_groups, bad_points, total_cells = (int(v) for v in info.numpy())
            if bad_groups:
                raise ValueError(f"{names[1]}: {bad_groups} entries outside 0..{G - 1}")
            if bad_points:
                raise ValueError(f"{names[0]}: {bad_points} points with non-finite coordinates")
            cell_count = wp.zeros(max(total_cells, 1), dtype=wp.int32)
            cell_start = wp.zeros(max(total_cells, 1), dtype=wp.int32)
            sorted_points = wp.empty(max(n, 1), dtype=wp.vec3)
            point_index = wp.empty(max(n, 1), dtype=wp.int32)
            if n:
                keys = wp.empty(2 * n, dtype=wp.int32)
                order = wp.empty(2 * n, dtype=wp.int32)
                wp.launch(K.point_cells_kernel, dim=n, inputs=[pts, grp, origin, dims, cell_offset, cell_size],
                          outputs=[keys, order, cell_count])
                wp.utils.radix_sort_pairs(keys, order, n)  # stable: a cell keeps input order
                wp.utils.array_scan(cell_count, cell_start, inclusive=False)
                wp.launch(K.gather_sorted_kernel, dim=n, inputs=[pts, grp, origin, order],
                          outputs=[sorted_points, point_index])
        grid = K.PointGrid()
        grid.points = sorted_points
        grid.point_index = point_index
        grid.cell_start = cell_start
        grid.cell_count = cell_count
        grid.group_origin = origin
        grid.group_extent = group_extent
        grid.group_dims = dims
        grid.group_cell_offset = cell_offset
        grid.group_cell_size = cell_size
        self.grid = grid
        self.total_cells = total_cells

    def grouped_points(self) -> wp.array:
        """The indexed points in their own frame, in index order: each group's points are
        contiguous, from group_start[g] for group_count[g] points."""
        out = wp.empty(max(self.num_points, 1), dtype=wp.vec3, device=self.device)
        if self.num_points:
            wp.launch(K.gather_points_kernel, dim=self.num_points, inputs=[self.source_points, self.grid.point_index],
                      outputs=[out], device=self.device)
        return out

    def local_points(self) -> wp.array:
        """The indexed points relative to their group's origin, in their original order (the
        frame grid_nearest_local works in)."""
        out = wp.empty(max(self.num_points, 1), dtype=wp.vec3, device=self.device)
        if self.num_points:
            wp.launch(K.local_points_kernel, dim=self.num_points,
                      inputs=[self.source_points, self.source_groups, self.grid.group_origin], outputs=[out],
                      device=self.device)
        return out

    @property
    def cell_size(self) -> np.ndarray:
        """Cell edge of every group (host copy)."""
        return self.grid.group_cell_size.numpy()

    def query(self, queries: Any, query_group: Any, max_distance: float = math.inf) -> tuple[Any, Any]:
        """Nearest point of group query_group[i] to queries[i] within max_distance (inclusive):
        (index into the indexed points or -1, distance or inf), as the kind of `queries`."""
        kind = _arrays.array_kind(queries)
        q = as_points(queries, self.device, "queries")
        check_finite_points(q, "queries", self.device)
        qg = _arrays.to_warp(query_group, wp.int32, self.device, "query_group", shape=(q.shape[0],))
        check_int_range(qg, 0, self.num_groups - 1, "query_group", self.device)
        max_d2 = _max_d2(max_distance)
        with _arrays.torch_stream(self.device, queries, query_group):
            index = wp.empty(q.shape[0], dtype=wp.int32)
            d2 = wp.empty(q.shape[0], dtype=float)
            if q.shape[0]:
                wp.launch(K.nearest_in_group_kernel, dim=q.shape[0], inputs=[self.grid, q, qg, max_d2],
                          outputs=[index, d2])
        return _arrays.from_warp(index, kind), _arrays.from_warp(_sqrt_inplace(d2), kind)

    def estimate_normals(self, radius: float | None = None, radius_cells: float = 2.0) -> wp.array:
        """PCA normals of the indexed points, in their original order (Warp array). The
        neighbourhood is `radius` metres, or by default `radius_cells` cell edges of the point's
        group (about 30 neighbours on a surface cloud at cells_per_point=1)."""
        normals = wp.zeros(max(self.num_points, 1), dtype=wp.vec3, device=self.device)
        if self.num_points:
            fixed = float(radius) if radius is not None else -1.0
            if radius is not None and not radius > 0:
                raise ValueError(f"radius must be positive, got {radius}")
            wp.launch(K.estimate_normals_kernel, dim=self.num_points,
                      inputs=[self.grid, self.source_points, self.source_groups, float(radius_cells), fixed],
                      outputs=[normals], device=self.device)
        return normals[: self.num_points]


def as_points(x: Any, device: str, name: str, count: int | None = None) -> wp.array:
    """(N, 3) points of any supported kind, or a Warp vec3 array, as a Warp vec3 array."""
    if _arrays.is_warp(x) and x.dtype == wp.vec3 and x.ndim == 1:
        if count is not None and x.shape[0] != count:
            raise ValueError(f"{name} must hold {count} points, got {x.shape[0]}")
        return _arrays.to_warp(x, wp.vec3, device, name)
    return _arrays.to_warp(x, wp.vec3, device, name, shape=(count, 3))


def check_finite_points(points: wp.array, name: str, device: str) -> None:
    """Raise ValueError when a point has a NaN or infinite coordinate (one host read): a NaN
    query would otherwise come back as 'nothing within max_distance', a wrong answer that
    looks like a right one."""
    if points.shape[0]:
        count = wp.zeros(1, dtype=wp.int32, device=device)
        wp.launch(K.count_non_finite_kernel, dim=points.shape[0], inputs=[points], outputs=[count], device=device)
        bad = int(count.numpy()[0])
        if bad:
            raise ValueError(f"{name}: {bad} points with non-finite coordinates")


def _max_d2(max_distance: float) -> float:
    d = float(max_distance)
    if math.isnan(d) or d < 0:
        raise ValueError(f"max_distance must be >= 0 (inf for unbounded), got {max_distance}")
    return math.inf if math.isinf(d) else d * d


def _sqrt_inplace(d2: wp.array) -> wp.array:
    if d2.shape[0]:
        wp.launch(K.sqrt_kernel, dim=d2.shape[0], inputs=[d2], device=d2.device)
    return d2


def int_range(values: wp.array, device: str) -> tuple[int, int]:
    """(min, max) of an int32 Warp array with one host read; (INT_MAX, -INT_MAX) when empty."""
    out = wp.array([_INT_MAX, -_INT_MAX], dtype=wp.int32, device=device)
    if values.shape[0]:
        wp.launch(K.int_range_kernel, dim=values.shape[0], inputs=[values], outputs=[out], device=device)
    lo, hi = (int(v) for v in out.numpy())
    return lo, hi


def check_int_range(values: wp.array, lo: int, hi: int, name: str, device: str) -> None:
    if values.shape[0]:
        vmin, vmax = int_range(values, device)
        if vmin < lo or vmax > hi:
            raise ValueError(f"{name} must lie in {lo}..{hi}, got values in {vmin}..{vmax}")


def index_models(model_points: Any, model_batch: Any, instance_model: Any, num_instances: int, device: str,
                 model_index: PointGridIndex | None = None) -> tuple[PointGridIndex, np.ndarray]:
    """Index the model clouds (group = model id; model ids 0..max(model_batch)) unless a
    prebuilt index is given, and validate instance_model (default: instance b uses model b)
    against them. Returns the index and instance_model as host int64."""
    B = num_instances
    if instance_model is None:
        inst_model = np.arange(B, dtype=np.int64)
    else:
        inst_model = np.asarray(_arrays.to_numpy(instance_model)).astype(np.int64)
        if inst_model.shape != (B,):
            raise ValueError(f"instance_model must have shape ({B},), got {inst_model.shape}")
    if model_index is None:
        mb = _arrays.to_warp(model_batch, wp.int32, device, "model_batch")
        lo, hi = int_range(mb, device)
        if mb.shape[0] and lo < 0:
            raise ValueError(f"model_batch must be non-negative, got a minimum of {lo}")
        model_index = PointGridIndex(model_points, mb, max(hi + 1 if mb.shape[0] else 0, 1), device=device,
                                     names=("model_points", "model_batch"))
    elif model_index.device != device:
        raise ValueError(f"model_index lives on {model_index.device}, the other inputs on {device}")
    if B and (inst_model.min() < 0 or inst_model.max() >= model_index.num_groups):
        raise ValueError(f"instance_model must lie in 0..{model_index.num_groups - 1} (the models of model_batch), "
                         f"got values in {inst_model.min()}..{inst_model.max()}")
    return model_index, inst_model


def nearest_surface(
    query_points: Any,
    model_points: Any,
    model_batch: Any,
    poses: Any,
    instance_model: Any = None,
    query_batch: Any = None,
    instance_sample: Any = None,
    max_distance: float = math.inf,
    *,
    model_index: PointGridIndex | None = None,
) -> tuple[Any, Any, Any]:
    """For each query point, the nearest point of the posed model instances.

    query_points (N, 3) world coordinates; model_points (M, 3) canonical model clouds in model
    coordinates, model_batch (M,) the model id of each point; poses (B, 4, 4) model -> world of
    each instance; instance_model (B,) the model of each instance (default: instance b is model
    b). With query_batch (N,) and instance_sample (B,), a query of sample s only matches the
    instances of sample s (several scenes in one batch); without them every query sees every
    instance. max_distance bounds the search (see the module docstring).

    Returns (point_index (N,) into model_points or -1, instance (N,) or -1, distance (N,) or
    inf), as the kind of query_points. Ties go to the smaller instance, then the smaller point
    index. A prebuilt `model_index` (PointGridIndex over the same model_points/model_batch)
    skips re-indexing the models.
    """
    kind = _arrays.array_kind(query_points)
    device = _arrays.normalize_device(_arrays.common_device(
        query_points, model_points, model_batch, poses, instance_model, query_batch, instance_sample,
        name="nearest_surface inputs"))
    q = as_points(query_points, device, "query_points")
    check_finite_points(q, "query_points", device)
    n = q.shape[0]
    T = check_rigid(poses, "poses", stack=True)
    B = T.shape[0]
    model_index, inst_model = index_models(model_points, model_batch, instance_model, B, device, model_index)
    # instances grouped by sample, ascending within a sample (tie order)
    if (query_batch is None) != (instance_sample is None):
        raise ValueError("query_batch and instance_sample must be given together (or neither)")
    if instance_sample is None:
        inst_sample = np.zeros(B, dtype=np.int64)
        qs = wp.zeros(n, dtype=wp.int32, device=device)
        num_samples = 1
    else:
        inst_sample = np.asarray(_arrays.to_numpy(instance_sample)).astype(np.int64)
        if inst_sample.shape != (B,):
            raise ValueError(f"instance_sample must have shape ({B},), got {inst_sample.shape}")
        if B and inst_sample.min() < 0:
            raise ValueError("instance_sample must be non-negative")
        qs = _arrays.to_warp(query_batch, wp.int32, device, "query_batch", shape=(n,))
        qlo, qhi = int_range(qs, device)
        if n and qlo < 0:
            raise ValueError(f"query_batch must be non-negative, got a minimum of {qlo}")
        num_samples = max(int(inst_sample.max(initial=-1)) + 1, (qhi + 1) if n else 0, 1)
    order = np.argsort(inst_sample, kind="stable").astype(np.int32)
    start = np.zeros(num_samples + 1, dtype=np.int32)
    np.cumsum(np.bincount(inst_sample, minlength=num_samples), out=start[1:])
    max_d2 = _max_d2(max_distance)
    with _arrays.torch_stream(device, query_points, model_points, poses):
        rot = wp.array(T[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=device)
        trans = wp.array(T[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=device)
        sample_start = wp.array(start, dtype=wp.int32, device=device)
        sample_instances = wp.array(order if B else np.zeros(1, np.int32), dtype=wp.int32, device=device)
        inst_model_wp = wp.array(inst_model.astype(np.int32) if B else np.zeros(1, np.int32), dtype=wp.int32,
                                 device=device)
        if B == 0:
            rot = wp.zeros(1, dtype=wp.mat33, device=device)
            trans = wp.zeros(1, dtype=wp.vec3, device=device)
        point_index = wp.empty(n, dtype=wp.int32, device=device)
        instance = wp.empty(n, dtype=wp.int32, device=device)
        distance = wp.empty(n, dtype=float, device=device)
        if n:
            wp.launch(K.nearest_posed_kernel, dim=n,
                      inputs=[model_index.grid, q, qs, sample_start, sample_instances, inst_model_wp, rot, trans, max_d2],
                      outputs=[point_index, instance, distance], device=device)
    return (_arrays.from_warp(point_index, kind), _arrays.from_warp(instance, kind),
            _arrays.from_warp(distance, kind))
