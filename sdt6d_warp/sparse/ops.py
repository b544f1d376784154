"""Voxelization, grid coarsening, coarse-to-fine feature lifting and window partitioning.

The bookkeeping around the sparse convolutions of SDT-6D (paper Sec. 3.2-3.5):
  voxelize          points (+ per-point features) -> SparseTensor at voxel size theta, with the
                    point -> voxel index and the grid origin
  coarsen           SparseTensor -> the same voxel set at factor x coarser voxels, features averaged
                    or max-pooled (the RoI head's input at 10 theta), with the fine -> coarse index
  lift              the fine voxels whose coarse parent is in a kept coarse subset, and that parent
                    (the paper's feature lifting, Sec. 3.3); lift_features also concatenates the
                    parent's features onto each kept fine voxel
  window_partition  non-overlapping cubic windows (optionally shifted) for window self-attention
                    (Sec. 3.5, SphereFormer style): window id per voxel, sorted order, offsets

voxelize, coarsen and window_partition are one sort-and-segment pattern (kernels/sparse_ops.py):
each element gets a 64-bit grid key (mixed radix over batch and the grid's x, y, z extents), a
stable radix sort over just the key's bits orders the elements, and group heads are prefix-summed
into dense ids. So voxels, coarse voxels and windows are numbered in (batch, x, y, z)
lexicographic order, members of a group stay in input order, and batches never share a group.
Results are identical run to run and across devices; per-group reductions walk their members in
that order with float64 accumulation (no float atomics), and their gradients are hand-written
(mean: grad / count to every member; max: grad to the arg-max member). lift looks the fine voxels'
parent sites up in the project's voxel hash table (kernels/hashmap.py) built over the coarse
sites, so the coarse set may be any SparseTensor (a subset, or the output of convolutions).

Grid convention (spconv's SparseConvTensor): indices [batch, x, y, z] int32, non-negative sites.
Site v of a grid with `voxel_size` s and `origin` o covers [o + v s, o + (v + 1) s) per axis, centre
o + (v + 0.5) s. World coordinates may be negative; the site is floor((p - o) / s) in float64, so a
point exactly on a voxel boundary belongs to the upper voxel. A factor-f coarse grid shares the fine
grid's origin, so the coarse parent of fine site v is floor(v / f), exactly.

Inputs are torch tensors (numpy arrays are accepted and converted); outputs are torch tensors on
the inputs' device. Warp runs on torch's current CUDA stream.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import warp as wp

from .. import _arrays
from ..hashmap import COORD_MAX, MAX_BATCH, VoxelHashTable
from ..kernels import sparse_ops as K
from ..kernels import voxelize as VK
from .tensor import SparseTensor

SITE_MAX = COORD_MAX  # largest site per axis: the hash key range, which kernels/voxelize.py enforces
VOXEL_REDUCTIONS = ("mean", "max", "first")
POOL_REDUCTIONS = ("mean", "max")

__all__ = ["voxelize", "voxel_centers", "coarsen", "lift", "lift_features", "window_partition", "WindowPartition"]


# ----------------------------------------------------------------------------------------------
# sort-and-segment core
# ----------------------------------------------------------------------------------------------
@dataclass
class _Groups:
    sorted_rows: torch.Tensor  # (n,) int32: input rows in group order
    group_of_row: torch.Tensor  # (n,) int32
    starts: torch.Tensor  # (G + 1,) int32: group g is sorted_rows[starts[g]:starts[g + 1]]
    coords: torch.Tensor  # (G, 4) int32: the unpacked key of each group

    @property
    def count(self) -> int:
        return self.coords.shape[0]


def _key_buffers(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    # radix_sort_pairs needs 2n of storage for both keys and values
    return torch.empty(2 * n, dtype=torch.int64, device=device), torch.empty(2 * n, dtype=torch.int32, device=device)


def _group_sorted(keys: torch.Tensor, rows: torch.Tensor, n: int, key_bits: int, dims, lo, device: str) -> _Groups:
    """Group the first n (grid key, row) pairs of the 2n-long buffers by key (one host read)."""
    tdev = keys.device
    if n == 0:
        empty = torch.empty(0, dtype=torch.int32, device=tdev)
        return _Groups(empty, empty, torch.zeros(1, dtype=torch.int32, device=tdev),
                       torch.empty((0, 4), dtype=torch.int32, device=tdev))
    wkeys = wp.from_torch(keys, dtype=wp.uint64)
    wrows = wp.from_torch(rows)
    wp.utils.radix_sort_pairs(wkeys, wrows, n, 0, key_bits)
    sorted_keys, sorted_rows = wkeys[:n], wrows[:n]
    heads = torch.empty(n, dtype=torch.int32, device=tdev)
    scan = torch.empty(n, dtype=torch.int32, device=tdev)
    wheads, wscan = wp.from_torch(heads), wp.from_torch(scan)
    wp.launch(K.group_heads_kernel, dim=n, inputs=[sorted_keys], outputs=[wheads], device=device)
    wp.utils.array_scan(wheads, wscan, inclusive=True)
    count = int(scan[n - 1].item())
    group_of_row = torch.empty(n, dtype=torch.int32, device=tdev)
    starts = torch.empty(count + 1, dtype=torch.int32, device=tdev)
    coords = torch.empty((count, 4), dtype=torch.int32, device=tdev)
    wp.launch(
        K.group_fill_kernel, dim=n, inputs=[sorted_keys, sorted_rows, wscan, n, wp.vec3i(*dims), wp.vec3i(*lo)],
        outputs=[wp.from_torch(group_of_row), wp.from_torch(starts), wp.from_torch(coords)], device=device,
    )
    return _Groups(rows[:n], group_of_row, starts, coords)


def _group_sites(indices: torch.Tensor, batch_count: int, spatial_shape: Sequence[int], divisor: Sequence[int],
                 shift: Sequence[int], device: str, name: str) -> _Groups:
    """Group sites [batch, x, y, z] of a grid of `spatial_shape` by floor((v + shift) / divisor).

    The cells of the sites of [0, spatial_shape) span lo..hi per axis; a grid key over
    (batch_count, hi - lo + 1) numbers them in (batch, x, y, z) order in the fewest bits."""
    lo = [(0 + s) // d for s, d in zip(shift, divisor)]  # Python's // floors
    dims = [(e - 1 + s) // d - l + 1 for e, s, d, l in zip(spatial_shape, shift, divisor, lo)]
    cells = batch_count * dims[0] * dims[1] * dims[2]
    if cells > 1 << 64:
        raise ValueError(f"{name}: a grid of {batch_count} x {dims} cells does not fit 64-bit keys")
    key_bits = max(1, (cells - 1).bit_length())
    n = indices.shape[0]
    keys, rows = _key_buffers(n, indices.device)
    if n == 0:
        return _group_sorted(keys, rows, 0, key_bits, dims, lo, device)
    errors = torch.zeros(1, dtype=torch.int32, device=indices.device)
    wp.launch(
        K.site_keys_kernel, dim=n,
        inputs=[wp.from_torch(indices.contiguous()), batch_count, wp.vec3i(*shift), wp.vec3i(*divisor),
                wp.vec3i(*lo), wp.vec3i(*dims)],
        outputs=[wp.from_torch(keys[:n], dtype=wp.uint64), wp.from_torch(rows[:n]), wp.from_torch(errors)],
        device=device,
    )
    bad = int(errors.item())
    if bad:
        raise ValueError(f"{name}: {bad} sites lie outside spatial_shape {list(spatial_shape)} or batch "
                         f"0..{batch_count - 1}")
    return _group_sorted(keys, rows, n, key_bits, dims, lo, device)


# ----------------------------------------------------------------------------------------------
# differentiable per-group reduction
# ----------------------------------------------------------------------------------------------
_WARP_FLOATS = (torch.float16, torch.float32, torch.float64)


class _SegmentReduce(torch.autograd.Function):
    """out[g] = reduce(values[rows of group g]); reduce is 'mean' or 'max' (per channel)."""

    @staticmethod
    def forward(ctx, values, sorted_rows, starts, group_of_row, reduce, device):
        # Warp has no bfloat16: other float types are reduced in float32 and cast back
        work = (values if values.dtype in _WARP_FLOATS else values.float()).detach().contiguous()
        count, channels = starts.shape[0] - 1, work.shape[1]
        out = torch.empty((count, channels), dtype=work.dtype, device=work.device)
        outputs = [out]
        if reduce == "max":
            arg_max = torch.empty((count, channels), dtype=torch.int64, device=work.device)
            outputs.append(arg_max)
        if count and channels:
            kernel = K.segment_mean_kernel if reduce == "mean" else K.segment_max_kernel
            with _arrays.torch_stream(device, values):
                wp.launch(kernel, dim=(count, channels),
                          inputs=[wp.from_torch(work), wp.from_torch(sorted_rows), wp.from_torch(starts)],
                          outputs=[wp.from_torch(o) for o in outputs], device=device)
        ctx.reduce = reduce
        ctx.num_rows = values.shape[0]
        if reduce == "mean":
            # counts in float32 at least: bfloat16 cannot hold every count exactly
            sizes = (starts[1:] - starts[:-1]).to(torch.float64 if values.dtype == torch.float64 else torch.float32)
            ctx.save_for_backward(group_of_row.long(), sizes)
        else:
            ctx.save_for_backward(arg_max)
        return out.to(values.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        if ctx.reduce == "mean":
            group_of_row, sizes = ctx.saved_tensors
            grad_values = (grad_out.to(sizes.dtype) / sizes[:, None])[group_of_row].to(grad_out.dtype)
        else:
            (arg_max,) = ctx.saved_tensors
            grad_values = grad_out.new_zeros((ctx.num_rows, grad_out.shape[1]))
            # groups are disjoint, so every (row, channel) receives at most one gradient
            grad_values.scatter_(0, arg_max, grad_out)
        return grad_values, None, None, None, None, None


def _reduce_groups(values: torch.Tensor, groups: _Groups, reduce: str, device: str) -> torch.Tensor:
    if reduce != "first" and not values.is_floating_point():
        raise ValueError(f"features must be floating point for reduce={reduce!r}, got {values.dtype}")
    if reduce == "first":
        return values[groups.sorted_rows[groups.starts[:-1].long()].long()]
    return _SegmentReduce.apply(values, groups.sorted_rows, groups.starts, groups.group_of_row, reduce, device)


# ----------------------------------------------------------------------------------------------
# argument checks
# ----------------------------------------------------------------------------------------------
def _as_tensor(x, name: str, device: torch.device | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if _arrays.is_warp(x):
        return wp.to_torch(x)
    try:
        return torch.as_tensor(np.asarray(x), device=device)
    except Exception as exc:
        raise TypeError(f"{name} must be a torch tensor or an array, got {type(x).__name__}") from exc


def _check_choice(value: str, choices: Sequence[str], name: str) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def _triple(value, name: str, minimum: int | None) -> tuple[int, int, int]:
    vals = tuple(value) if isinstance(value, (tuple, list)) else (value,) * 3
    if len(vals) != 3 or any(isinstance(v, bool) or int(v) != v for v in vals):
        raise ValueError(f"{name} must be an int or three ints, got {value!r}")
    if minimum is not None and min(vals) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return tuple(int(v) for v in vals)


def _device(t: torch.Tensor) -> str:
    return _arrays.device_of(t)


# ----------------------------------------------------------------------------------------------
# voxelize
# ----------------------------------------------------------------------------------------------
def voxelize(
    points,
    features=None,
    voxel_size: float = None,
    batch=None,
    reduce: str = "mean",
    origin=None,
    batch_size: int | None = None,
    centroid_offset: bool = False,
) -> tuple[SparseTensor, torch.Tensor, torch.Tensor]:
    """Quantise points into a sparse voxel grid.

    points: (N, 3) float coordinates in metres (any sign). features: (N, C) per-point features or
    None. voxel_size: edge length in metres. batch: (N,) int sample id per point, or None for one
    sample. reduce: how a voxel combines its points' features: "mean", "max" (per channel) or
    "first" (the point of lowest index). origin: (3,) or (B, 3) grid origin in metres; by default
    each sample's origin is voxel_size * floor(min point / voxel_size), so its lowest occupied
    site is 0 on every axis. batch_size: number of samples (default max(batch) + 1).
    centroid_offset: append three channels, the mean of the voxel's points minus the voxel centre,
    in voxel units (in [-0.5, 0.5)); for the paper's P_sdf input (x, y, z, phi) pass phi as
    `features` with centroid_offset=True to get [mean phi, offset x, offset y, offset z].

    Features: the reduced `features` (then the offset if asked); with neither, one channel of
    ones (occupancy). Gradients flow from the voxel features back to `features`.

    Returns (tensor, point_to_voxel, origin): a SparseTensor with voxel_size and origin set,
    spatial_shape covering every site, voxels in (batch, x, y, z) order; point_to_voxel (N,)
    int64; origin (B, 3) float64, or (3,) when `batch` is None.
    """
    _check_choice(reduce, VOXEL_REDUCTIONS, "reduce")
    if voxel_size is None or not np.isfinite(float(voxel_size)) or float(voxel_size) <= 0:
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    voxel_size = float(voxel_size)
    points = _as_tensor(points, "points")
    if points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be (N, 3) floating point, got shape {tuple(points.shape)} {points.dtype}")
    tdev = points.device
    device = _device(points)
    n = points.shape[0]
    if features is not None:
        features = _as_tensor(features, "features", tdev)
        if features.dim() != 2 or features.shape[0] != n:
            raise ValueError(f"features must be (N={n}, C), got shape {tuple(features.shape)}")
        if features.device != tdev:
            raise ValueError(f"features on {features.device} but points on {tdev}")
    single = batch is None
    if single:
        batch_ids = torch.zeros(n, dtype=torch.int32, device=tdev)
        if batch_size not in (None, 1):
            raise ValueError(f"batch_size={batch_size} needs a batch argument")
        batch_size = 1
    else:
        batch = _as_tensor(batch, "batch", tdev)
        if batch.dim() != 1 or batch.shape[0] != n or batch.is_floating_point():
            raise ValueError(f"batch must be (N={n},) integer sample ids, got shape {tuple(batch.shape)} {batch.dtype}")
        if batch.device != tdev:
            raise ValueError(f"batch on {batch.device} but points on {tdev}")
        if batch_size is None:
            batch_size = int(batch.max().item()) + 1 if n else 1
        _arrays.check_integer_cast(batch, np.int32, "batch")  # no wrap-around into a valid id
        batch_ids = batch.to(torch.int32)
    batch_size = int(batch_size)
    if not 1 <= batch_size <= MAX_BATCH + 1:
        raise ValueError(f"batch_size must be in 1..{MAX_BATCH + 1}, got {batch_size}")

    points64 = points.detach().to(torch.float64).contiguous()
    origin_t = _origin(points64, batch_ids.long(), batch_size, voxel_size, origin, single)
    origin_rows = origin_t.reshape(-1, 3).expand(batch_size, 3).contiguous()

    sites = torch.empty((n, 4), dtype=torch.int32, device=tdev)
    stats = torch.zeros(7, dtype=torch.int32, device=tdev)
    with _arrays.torch_stream(device, points):
        if n:
            wp.launch(
                VK.point_sites_kernel, dim=n,
                inputs=[wp.from_torch(points64, dtype=wp.vec3d), wp.from_torch(batch_ids.contiguous()),
                        wp.from_torch(origin_rows, dtype=wp.vec3d), voxel_size, batch_size],
                outputs=[wp.from_torch(sites), wp.from_torch(stats)], device=device,
            )
        non_finite, below, beyond, bad_batch, *extent = stats.tolist()
        if bad_batch:
            raise ValueError(f"batch: {bad_batch} ids outside 0..{batch_size - 1}")
        if non_finite:
            raise ValueError(f"points: {non_finite} points with non-finite coordinates")
        if below:
            raise ValueError(f"points: {below} points lie below the given origin (site < 0)")
        if beyond:
            raise ValueError(f"points: {beyond} points lie more than {SITE_MAX} voxels of {voxel_size} m from the "
                             f"origin; use a larger voxel_size or split the scene")
        spatial_shape = [e + 1 for e in extent] if n else [1, 1, 1]
        groups = _group_sites(sites, batch_size, spatial_shape, (1, 1, 1), (0, 0, 0), device, "points")

    parts = []
    if features is not None:
        parts.append(_reduce_groups(features, groups, reduce, device))
    if centroid_offset:
        centroid = _reduce_groups(points64, groups, "mean", device)
        centre = origin_rows[groups.coords[:, 0].long()] + (groups.coords[:, 1:].double() + 0.5) * voxel_size
        offset = (centroid - centre) / voxel_size
        dtype = features.dtype if features is not None else points.dtype
        parts.append(offset.to(dtype))
    if not parts:
        parts.append(torch.ones((groups.count, 1), dtype=points.dtype, device=tdev))
    voxel_features = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
    # sites computed on the grid sized to hold them: no index check needed
    tensor = SparseTensor(voxel_features, groups.coords, spatial_shape, batch_size,
                          voxel_size=voxel_size, origin=origin_t, check_indices=False)
    return tensor, groups.group_of_row.long(), origin_t


def voxel_centers(x: SparseTensor) -> torch.Tensor:
    """(N, 3) float64 world coordinates of the voxel centres, origin[batch] + (v + 0.5) * voxel_size
    (origin (3,) or (B, 3)); e.g. the query points of nearest-surface targets."""
    _check_sparse(x, "x")
    if x.voxel_size is None or x.origin is None:
        raise ValueError("x has no metric frame: voxel_size and origin must be set (voxelize sets them)")
    origin = _as_tensor(x.origin, "x.origin").to(device=x.device, dtype=torch.float64)
    if origin.shape == (3,):
        origin = origin.expand(x.batch_size, 3)
    elif origin.shape != (x.batch_size, 3):
        raise ValueError(f"x.origin must have shape (3,) or ({x.batch_size}, 3), got {tuple(origin.shape)}")
    sites = x.indices.long()
    return origin[sites[:, 0]] + (sites[:, 1:].double() + 0.5) * float(x.voxel_size)


def _origin(points64: torch.Tensor, batch_ids: torch.Tensor, batch_size: int, voxel_size: float, origin,
            single: bool) -> torch.Tensor:
    tdev = points64.device
    if origin is not None:
        o = _as_tensor(origin, "origin").to(device=tdev, dtype=torch.float64)
        if o.shape == (3,) and single:
            pass
        elif o.shape == (3,):
            o = o.expand(batch_size, 3).clone()
        elif single or o.shape != (batch_size, 3):
            want = "(3,)" if single else f"(3,) or ({batch_size}, 3)"
            raise ValueError(f"origin must have shape {want}, got {tuple(o.shape)}")
        if not torch.isfinite(o).all():
            raise ValueError("origin must be finite")
        return o
    lowest = torch.full((batch_size, 3), float("inf"), dtype=torch.float64, device=tdev)
    if points64.shape[0] and single:
        lowest = points64.amin(0, keepdim=True)
    elif points64.shape[0]:
        # clamped only to keep the scatter in bounds: bad ids and non-finite points (which can
        # spoil the minimum) are reported by the site kernel before anything uses the origin
        lowest = lowest.scatter_reduce(0, batch_ids[:, None].clamp(0, batch_size - 1).expand(-1, 3), points64,
                                       reduce="amin")
    o = torch.floor(lowest / voxel_size) * voxel_size
    # rounding of the product may land an ulp above the minimum: step one voxel down then
    o = torch.where(o > lowest, o - voxel_size, o)
    o = torch.where(torch.isfinite(o), o, torch.zeros_like(o))  # samples without points
    return o[0] if single else o


# ----------------------------------------------------------------------------------------------
# coarsen
# ----------------------------------------------------------------------------------------------
def _check_sparse(x, name: str) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"{name} must be a SparseTensor, got {type(x).__name__}")


def coarsen(x: SparseTensor, factor: int, reduce: str = "mean") -> tuple[SparseTensor, torch.Tensor]:
    """The voxel set of `x` on a factor x coarser grid: coarse site floor(v / factor) per axis.

    Features of the fine voxels sharing a coarse voxel are averaged (reduce="mean") or max-pooled
    per channel ("max"); gradients flow back to x.features. The result has voxel_size
    x.voxel_size * factor (when x.voxel_size is set) and the same origin, spatial_shape
    ceil(x.spatial_shape / factor), coarse voxels in (batch, x, y, z) order and a fresh
    kernel-map cache. Returns (coarse, fine_to_coarse (N,) int64).
    """
    _check_sparse(x, "x")
    _check_choice(reduce, POOL_REDUCTIONS, "reduce")
    if int(factor) != factor or int(factor) < 1:
        raise ValueError(f"factor must be a positive int, got {factor!r}")
    factor = int(factor)
    device = _device(x.indices)
    with _arrays.torch_stream(device, x.indices):
        groups = _group_sites(x.indices, x.batch_size, x.spatial_shape, (factor,) * 3, (0, 0, 0), device, "x.indices")
    features = _reduce_groups(x.features, groups, reduce, device)
    shape = [(s + factor - 1) // factor for s in x.spatial_shape]
    voxel_size = None if x.voxel_size is None else x.voxel_size * factor
    coarse = SparseTensor(features, groups.coords, shape, x.batch_size, voxel_size=voxel_size, origin=x.origin,
                          check_indices=False)  # the grouping checked the fine sites
    return coarse, groups.group_of_row.long()


# ----------------------------------------------------------------------------------------------
# lift
# ----------------------------------------------------------------------------------------------
def _factor_between(fine: SparseTensor, coarse: SparseTensor, factor) -> int:
    if factor is None:
        if fine.voxel_size is None or coarse.voxel_size is None:
            raise ValueError("factor is needed when fine or coarse has no voxel_size")
        ratio = coarse.voxel_size / fine.voxel_size
        factor = round(ratio)
        if factor < 1 or abs(ratio - factor) > 1e-6 * ratio:
            raise ValueError(f"coarse voxel_size {coarse.voxel_size} is not an integer multiple of fine "
                             f"voxel_size {fine.voxel_size}; pass factor")
    if int(factor) != factor or int(factor) < 1:
        raise ValueError(f"factor must be a positive int, got {factor!r}")
    return int(factor)


def _keep_mask(coarse_subset, count: int, tdev: torch.device) -> torch.Tensor:
    subset = _as_tensor(coarse_subset, "coarse_subset", tdev).to(tdev)
    if subset.dtype == torch.bool:
        if subset.shape != (count,):
            raise ValueError(f"coarse_subset as a mask must have shape ({count},), got {tuple(subset.shape)}")
        return subset.to(torch.uint8).contiguous()
    if subset.is_floating_point() or subset.dim() != 1:
        raise ValueError(f"coarse_subset must be a bool mask ({count},) or 1-D integer indices, got "
                         f"{tuple(subset.shape)} {subset.dtype}")
    keep = torch.zeros(count, dtype=torch.uint8, device=tdev)
    if subset.numel():
        lo, hi = (int(v) for v in torch.stack([subset.min(), subset.max()]).tolist())
        if lo < 0 or hi >= count:
            raise ValueError(f"coarse_subset indices must lie in 0..{count - 1}, got {lo}..{hi}")
        keep[subset.long()] = 1
    return keep


def lift(fine: SparseTensor, coarse: SparseTensor, coarse_subset, factor: int | None = None
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature lifting: the fine voxels whose coarse parent (site floor(v / factor)) is kept.

    coarse_subset: a bool mask over coarse's voxels or integer indices into them. factor: the
    grid ratio (default coarse.voxel_size / fine.voxel_size). Fine voxels whose parent site is
    not in `coarse` at all are not selected. Returns (selected (M,) int64 fine indices in
    ascending order, parent (M,) int64 indices into coarse); the caller concatenates
    coarse.features[parent] onto fine.features[selected] (or calls lift_features).
    """
    _check_sparse(fine, "fine")
    _check_sparse(coarse, "coarse")
    if fine.device != coarse.device:
        raise ValueError(f"fine on {fine.device} but coarse on {coarse.device}")
    if fine.batch_size != coarse.batch_size:
        raise ValueError(f"fine has batch_size {fine.batch_size} but coarse {coarse.batch_size}")
    factor = _factor_between(fine, coarse, factor)
    tdev = fine.indices.device
    device = _device(fine.indices)
    n_fine, n_coarse = fine.indices.shape[0], coarse.indices.shape[0]
    keep = _keep_mask(coarse_subset, n_coarse, tdev)
    empty = torch.empty(0, dtype=torch.int64, device=tdev)
    if n_fine == 0 or n_coarse == 0:
        return empty, empty.clone()
    with _arrays.torch_stream(device, fine.indices):
        table = VoxelHashTable(n_coarse, device=device)
        coarse_keys = table.pack(coarse.indices, name="coarse.indices")
        values = torch.arange(n_coarse, dtype=torch.int32, device=tdev)
        table.insert_keys_with_values(coarse_keys, wp.from_torch(values))
        if len(table) != n_coarse:
            raise ValueError(f"coarse.indices has {n_coarse - len(table)} repeated sites")
        parent = torch.empty(n_fine, dtype=torch.int32, device=tdev)
        flags = torch.empty(n_fine, dtype=torch.int32, device=tdev)
        scan = torch.empty(n_fine, dtype=torch.int32, device=tdev)
        wflags, wscan = wp.from_torch(flags), wp.from_torch(scan)
        wp.launch(
            K.lift_flags_kernel, dim=n_fine,
            inputs=[wp.from_torch(fine.indices.contiguous()), factor, table.table_keys, table.table_values,
                    wp.from_torch(keep)],
            outputs=[wp.from_torch(parent), wflags], device=device,
        )
        wp.utils.array_scan(wflags, wscan, inclusive=True)
        count = int(scan[n_fine - 1].item())
        selected = torch.empty(count, dtype=torch.int64, device=tdev)
        selected_parent = torch.empty(count, dtype=torch.int64, device=tdev)
        if count:
            wp.launch(K.compact_kernel, dim=n_fine, inputs=[wflags, wscan, wp.from_torch(parent)],
                      outputs=[wp.from_torch(selected), wp.from_torch(selected_parent)], device=device)
    return selected, selected_parent


def lift_features(fine: SparseTensor, coarse: SparseTensor, coarse_subset, factor: int | None = None
                  ) -> tuple[SparseTensor, torch.Tensor, torch.Tensor]:
    """lift(), then the lifted SparseTensor: the selected fine voxels with features
    [fine.features[selected], coarse.features[parent]] (C_fine + C_coarse channels), on the fine
    grid with a fresh kernel-map cache. Gradients flow to both feature sets.
    Returns (lifted, selected, parent)."""
    selected, parent = lift(fine, coarse, coarse_subset, factor)
    features = torch.cat([fine.features[selected], coarse.features[parent].to(fine.features.dtype)], dim=1)
    lifted = SparseTensor(features, fine.indices[selected], fine.spatial_shape, fine.batch_size,
                          voxel_size=fine.voxel_size, origin=fine.origin, check_indices=False)  # a subset of fine's
    return lifted, selected, parent


# ----------------------------------------------------------------------------------------------
# window partition
# ----------------------------------------------------------------------------------------------
@dataclass
class WindowPartition:
    """Voxels grouped into attention windows.

    window_id (N,) int64: the window of each voxel; windows are numbered in (batch, wx, wy, wz)
    order, so no window holds voxels of two samples. order (N,) int64: voxel indices sorted by
    window, ascending voxel index within a window (stable). offsets (W + 1,) int64: window w is
    order[offsets[w]:offsets[w + 1]]. counts (W,) int64. window_coords (W, 4) int32: [batch,
    wx, wy, wz] with wx = floor((x + shift) / window_size).
    """

    window_id: torch.Tensor
    order: torch.Tensor
    offsets: torch.Tensor
    counts: torch.Tensor
    window_coords: torch.Tensor
    window_size: tuple[int, int, int]
    shift: tuple[int, int, int]

    @property
    def num_windows(self) -> int:
        return self.counts.shape[0]

    def rank(self) -> torch.Tensor:
        """(N,) int64: each voxel's position inside its window (0 for the lowest voxel index)."""
        rank = torch.empty_like(self.order)
        sorted_pos = torch.arange(self.order.shape[0], device=self.order.device)
        rank[self.order] = sorted_pos - self.offsets[self.window_id[self.order]]
        return rank

    def padded_index(self, max_count: int | None = None, pad: int = -1) -> torch.Tensor:
        """(W, K) int64 voxel indices per window, `pad` past each window's count; K = max_count
        or the largest count (one host read). A window larger than max_count raises."""
        largest = int(self.counts.max().item()) if self.num_windows else 0
        width = largest if max_count is None else int(max_count)
        if largest > width:
            raise ValueError(f"max_count={max_count} but a window holds {largest} voxels")
        out = torch.full((self.num_windows, width), pad, dtype=torch.int64, device=self.order.device)
        if self.order.numel():
            out[self.window_id, self.rank()] = torch.arange(self.order.shape[0], device=self.order.device)
        return out


def window_partition(x: SparseTensor, window_size, shift=0) -> WindowPartition:
    """Partition the voxels of `x` into non-overlapping cubic (or box) windows.

    window_size: int or (wx, wy, wz) in voxels. shift: int or three ints added to the sites
    before the division, for shifted windows (Swin: window_size // 2); window of site v is
    floor((v + shift) / window_size) per axis, batch kept.
    """
    _check_sparse(x, "x")
    size = _triple(window_size, "window_size", 1)
    offset = _triple(shift, "shift", None)
    device = _device(x.indices)
    with _arrays.torch_stream(device, x.indices):
        groups = _group_sites(x.indices, x.batch_size, x.spatial_shape, size, offset, device, "x.indices")
    starts = groups.starts.long()
    return WindowPartition(
        window_id=groups.group_of_row.long(), order=groups.sorted_rows.long(), offsets=starts,
        counts=starts[1:] - starts[:-1], window_coords=groups.coords, window_size=size, shift=offset,
    )
