"""Kernel maps of sparse convolutions: which input site feeds which output site through which
kernel offset, built by the Warp kernels in sdt6d_warp.kernels.kernel_map over the voxel hash
table of sdt6d_warp.kernels.hashmap.

Three kinds, with spconv's semantics:
  submanifold   output sites = input sites (same rows, same order); odd kernel sizes only; the
                centre offset is the identity.
  strided       output sites are exactly {o : conv3d(occupancy, ones, stride, padding,
                dilation)[o] > 0} inside the output grid of get_conv_output_size(); they come in
                lexicographic (batch, x, y, z) order, so the map is the same run to run.
  inverse       not built: an inverse conv reads the map of the strided conv it undoes (the
                same KernelMap with the roles of nbr_out and nbr_in swapped), which restores
                exactly that conv's input sites in their original order.

A KernelMap holds both neighbour tables (see kernels/kernel_map.py) on the device of the
indices, plus, on first use, the compact pair lists the gather-GEMM algorithm runs on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
import warp as wp

from .. import _arrays
from ..hashmap import COORD_MAX, MAX_BATCH, HashTableFullError, slots_for
from ..kernels import kernel_map as K


def expand3(value, name: str) -> tuple[int, int, int]:
    """An int or a 3-sequence of ints -> a 3-tuple (spconv's expand_nd)."""
    if isinstance(value, int):
        return (value, value, value)
    vals = tuple(int(v) for v in value)
    if len(vals) != 3:
        raise ValueError(f"{name} must be an int or three ints, got {value!r}")
    return vals  # type: ignore[return-value]


def conv_output_shape(spatial_shape, kernel_size, stride, padding, dilation) -> list[int]:
    """spconv's get_conv_output_size: (n + 2p - d(k-1) - 1) // s + 1 per axis."""
    out = [(n + 2 * p - d * (k - 1) - 1) // s + 1
           for n, k, s, p, d in zip(spatial_shape, kernel_size, stride, padding, dilation)]
    if min(out) <= 0:
        raise ValueError(
            f"conv with kernel_size={kernel_size}, stride={stride}, padding={padding}, dilation={dilation} "
            f"leaves no output on spatial_shape={list(spatial_shape)} (output shape {out})"
        )
    return out


def _outputs_per_input(kernel_size, stride, dilation) -> int:
    """Exact upper bound on the outputs one input site reaches (the hash table's size)."""
    total = 1
    for k, s, d in zip(kernel_size, stride, dilation):
        total *= max(sum(1 for a in range(k) if (r - a * d) % s == 0) for r in range(s))
    return total


@dataclass
class PairList:
    """The map as pairs grouped by offset: pairs offsets[k]:offsets[k+1] belong to offset k.

    pair_in / pair_out are the input / output rows of each pair; pos_out[o, k] and
    pos_in[i, k] (built on request) give the pair index of (output o, offset k) and (input i,
    offset k), -1 where there is none, which lets a gather-GEMM result be reduced per site
    without atomics.
    """
    pair_in: torch.Tensor
    pair_out: torch.Tensor
    offsets: list[int]
    pos_out: torch.Tensor | None = None
    pos_in: torch.Tensor | None = None


@dataclass
class KernelMap:
    subm: bool
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    dilation: tuple[int, int, int]
    batch_size: int
    in_indices: torch.Tensor
    out_indices: torch.Tensor
    in_spatial_shape: list[int]
    out_spatial_shape: list[int]
    nbr_out: torch.Tensor  # [N_out, K] input row per (output, offset), -1 = none
    nbr_in: torch.Tensor  # [N_in, K] output row per (input, offset), -1 = none
    # metric frame of the input grid, restored by the inverse conv
    in_voxel_size: Any = None
    in_origin: Any = None
    _pairs: PairList | None = field(default=None, repr=False)
    # tables the convolution algorithms derive from this map on first use (the offset loop's
    # pieces, warp_tiles' sorted rows), keyed by (algorithm, its parameters); they live and die
    # with the map, so a cached map never recomputes them
    cache: dict = field(default_factory=dict, repr=False)

    @property
    def kernel_volume(self) -> int:
        return self.nbr_out.shape[1]

    @property
    def num_in(self) -> int:
        return self.nbr_in.shape[0]

    @property
    def num_out(self) -> int:
        return self.nbr_out.shape[0]

    def pairs(self, positions: bool = False) -> PairList:
        """The pair lists (cached); `positions` also builds pos_out / pos_in."""
        if self._pairs is None or (positions and self._pairs.pos_out is None):
            self._pairs = build_pairs(self.nbr_out, self.num_in, positions)
        return self._pairs

    def same_conv(self, kernel_size, stride, padding, dilation) -> bool:
        return (tuple(kernel_size), tuple(stride), tuple(padding), tuple(dilation)) == (
            self.kernel_size, self.stride, self.padding, self.dilation)


def _check_indices(indices: torch.Tensor, spatial_shape, batch_size: int, reach: int) -> None:
    if not isinstance(indices, torch.Tensor) or indices.dim() != 2 or indices.shape[1] != 4:
        raise ValueError(f"indices must be an (N, 4) int32 tensor [batch, x, y, z], got {getattr(indices, 'shape', indices)}")
    if indices.dtype != torch.int32:
        raise ValueError(f"indices must be int32, got {indices.dtype}")
    if not 1 <= batch_size <= MAX_BATCH + 1:
        raise ValueError(f"batch_size must be in 1..{MAX_BATCH + 1}, got {batch_size}")
    if max(spatial_shape) + reach > COORD_MAX:
        raise ValueError(f"spatial_shape {list(spatial_shape)} plus the kernel reach {reach} exceeds the "
                         f"hash key range ({COORD_MAX})")


def offsets_per_thread(device: str, count: int) -> tuple[int, int]:
    """(offsets per thread, threads per site): all offsets in one thread on the CPU, one on CUDA."""
    per = 1 if device.startswith("cuda") else max(1, count)
    return per, max(1, -(-count // per))


def _wp(t: torch.Tensor, dtype=None) -> wp.array:
    return wp.from_torch(t, dtype=dtype) if dtype is not None else wp.from_torch(t)


def _site_table(indices: torch.Tensor, spatial_shape, batch_size: int, device: str):
    """Hash table of the input sites (value = row) and whether the rows come in strictly ascending
    (batch, x, y, z) order; raises on duplicates or sites off the grid. The table gets four slots
    per site (load 1/4, not the hash table's default 1/2): nearly every lookup then ends at its
    first probe, which on scans of 10^5 sites saves more than the larger table costs."""
    n = indices.shape[0]
    capacity = slots_for(2 * n)
    keys = torch.full((capacity,), -1, dtype=torch.int64, device=indices.device)
    values = torch.full((capacity,), -1, dtype=torch.int32, device=indices.device)
    status = torch.zeros(4, dtype=torch.int32, device=indices.device)
    wk, wv = _wp(keys, wp.uint64), _wp(values)
    if n:
        wp.launch(K.insert_sites_kernel, dim=n, inputs=[_wp(indices), int(batch_size), wp.vec3i(*spatial_shape)],
                  outputs=[wk, wv, _wp(status)], device=device)
    entries, failed, off_grid, descents = status.tolist()
    if off_grid:
        raise ValueError(f"indices: {off_grid} sites outside batch 0..{batch_size - 1} x spatial_shape "
                         f"{list(spatial_shape)}")
    if failed:
        raise HashTableFullError(f"site table overflow with {n} sites")
    if entries != n:
        raise ValueError(f"indices: {n - entries} duplicate sites; every (batch, x, y, z) must occur once")
    return wk, wv, descents == 0


def build_subm_map(indices: torch.Tensor, spatial_shape, batch_size: int, kernel_size, dilation=1) -> KernelMap:
    """Submanifold map: outputs are the input sites; nbr_out[o, k] = row of o + (k - ks//2)*dil."""
    ks, dil = expand3(kernel_size, "kernel_size"), expand3(dilation, "dilation")
    if any(k % 2 == 0 for k in ks):
        raise ValueError(f"submanifold convolution needs odd kernel sizes (as spconv), got kernel_size={ks}")
    padding = tuple((k // 2) * d for k, d in zip(ks, dil))
    spatial_shape = [int(s) for s in spatial_shape]
    _check_indices(indices, spatial_shape, batch_size, max(padding))
    _arrays.init_warp()
    device = _arrays.device_of(indices)
    indices = indices.contiguous()
    n, kv = indices.shape[0], math.prod(ks)
    nbr_out = torch.full((n, kv), -1, dtype=torch.int32, device=indices.device)
    nbr_in = torch.full((n, kv), -1, dtype=torch.int32, device=indices.device)
    per, chunks = offsets_per_thread(device, kv // 2)
    with _arrays.torch_stream(device, indices):
        table_keys, table_values, ascending = _site_table(indices, spatial_shape, batch_size, device)
        # ascending sites (voxelizer and strided-conv outputs) find most z neighbours beside a hit
        if n and ascending and ks[2] == 3 and dil[2] == 1:
            wp.launch(K.subm_neighbors_sorted_kernel, dim=n,
                      inputs=[_wp(indices), wp.vec3i(*ks), wp.vec3i(*dil), table_keys, table_values],
                      outputs=[_wp(nbr_out), _wp(nbr_in)], device=device)
        elif n:
            wp.launch(K.subm_neighbors_kernel, dim=(n, chunks),
                      inputs=[_wp(indices), wp.vec3i(*ks), wp.vec3i(*dil), per, table_keys, table_values],
                      outputs=[_wp(nbr_out), _wp(nbr_in)], device=device)
    return KernelMap(True, ks, (1, 1, 1), padding, dil, int(batch_size), indices, indices, spatial_shape,
                     list(spatial_shape), nbr_out, nbr_in)


def build_conv_map(indices: torch.Tensor, spatial_shape, batch_size: int, kernel_size, stride=1, padding=0,
                   dilation=1) -> KernelMap:
    """Strided (regular) conv map with spconv's output sites, sorted by (batch, x, y, z)."""
    ks, st = expand3(kernel_size, "kernel_size"), expand3(stride, "stride")
    pad, dil = expand3(padding, "padding"), expand3(dilation, "dilation")
    if min(ks) < 1 or min(st) < 1 or min(dil) < 1 or min(pad) < 0:
        raise ValueError(f"kernel_size, stride, dilation must be >= 1 and padding >= 0, got {ks}, {st}, {dil}, {pad}")
    spatial_shape = [int(s) for s in spatial_shape]
    out_shape = conv_output_shape(spatial_shape, ks, st, pad, dil)
    reach = max(max(pad), max((k - 1) * d for k, d in zip(ks, dil)))
    _check_indices(indices, spatial_shape, batch_size, reach)
    _arrays.init_warp()
    device = _arrays.device_of(indices)
    indices = indices.contiguous()
    n, kv = indices.shape[0], math.prod(ks)
    dev = indices.device
    vks, vst, vpad, vdil = wp.vec3i(*ks), wp.vec3i(*st), wp.vec3i(*pad), wp.vec3i(*dil)
    per, chunks = offsets_per_thread(device, kv)
    with _arrays.torch_stream(device, indices):
        table_keys, table_values, _ = _site_table(indices, spatial_shape, batch_size, device)
        bound = max(1, min(n * _outputs_per_input(ks, st, dil), int(batch_size) * math.prod(out_shape)))
        capacity = slots_for(bound)
        out_keys = torch.full((capacity,), -1, dtype=torch.int64, device=dev)
        out_values = torch.full((capacity,), -1, dtype=torch.int32, device=dev)
        status = torch.zeros(2, dtype=torch.int32, device=dev)
        wok, wov = _wp(out_keys, wp.uint64), _wp(out_values)
        if n:
            wp.launch(K.conv_candidates_kernel, dim=(n, chunks),
                      inputs=[_wp(indices), vks, vst, vpad, vdil, wp.vec3i(*out_shape), bound, per],
                      outputs=[wok, wov, _wp(status)], device=device)
        n_out, failed = status.tolist()
        if failed:
            raise HashTableFullError(f"output site table overflow: more than {bound} outputs")
        sort_keys = torch.empty(2 * max(n_out, 1), dtype=torch.int64, device=dev)
        sort_vals = torch.zeros(2 * max(n_out, 1), dtype=torch.int32, device=dev)
        wsk = _wp(sort_keys, wp.uint64)
        out_indices = torch.empty((n_out, 4), dtype=torch.int32, device=dev)
        nbr_out = torch.empty((n_out, kv), dtype=torch.int32, device=dev)
        nbr_in = torch.full((n, kv), -1, dtype=torch.int32, device=dev)
        if n_out:
            wp.launch(K.gather_table_keys_kernel, dim=capacity, inputs=[wok, wov], outputs=[wsk], device=device)
            wp.utils.radix_sort_pairs(wsk, _wp(sort_vals), n_out)
            wp.launch(K.rank_sorted_keys_kernel, dim=n_out, inputs=[wsk, wok, wov], outputs=[_wp(out_indices)],
                      device=device)
            wp.launch(K.conv_neighbors_kernel, dim=(n_out, chunks),
                      inputs=[_wp(out_indices), vks, vst, vpad, vdil, per, table_keys, table_values],
                      outputs=[_wp(nbr_out), _wp(nbr_in)], device=device)
    return KernelMap(False, ks, st, pad, dil, int(batch_size), indices, out_indices, spatial_shape, out_shape,
                     nbr_out, nbr_in)


def pair_rows_per_block(device: str) -> int:
    """Output rows one thread of the pair-list build walks: a cache-sized run on the CPU, a few
    on CUDA (enough to shrink the scan, few enough to keep every SM busy)."""
    return 32 if device.startswith("cuda") else 256


def build_pairs(nbr_out: torch.Tensor, num_in: int, positions: bool = True) -> PairList:
    """Compact a neighbour table into per-offset pair lists (block counts -> scan -> fill)."""
    device = _arrays.device_of(nbr_out)
    n_out, kv = nbr_out.shape
    dev = nbr_out.device
    rows = pair_rows_per_block(device)
    blocks = -(-n_out // rows)
    counts = torch.empty(blocks * kv, dtype=torch.int32, device=dev)
    scan = torch.empty_like(counts)
    if positions:
        pos_out = torch.empty((n_out, kv), dtype=torch.int32, device=dev)
        pos_in = torch.full((num_in, kv), -1, dtype=torch.int32, device=dev)
    else:  # placeholders the kernel never touches
        pos_out = pos_in = torch.empty((1, 1), dtype=torch.int32, device=dev)
    per, chunks = offsets_per_thread(device, kv)
    with _arrays.torch_stream(device, nbr_out):
        if n_out:
            wnbr, wcounts, wscan = _wp(nbr_out), _wp(counts), _wp(scan)
            wp.launch(K.pair_block_count_kernel, dim=(blocks, chunks), inputs=[wnbr, rows, per], outputs=[wcounts],
                      device=device)
            wp.utils.array_scan(wcounts, wscan, inclusive=True)
            ends = scan.view(kv, blocks)[:, -1].tolist()  # one host read: the segment ends
        else:
            ends = [0] * kv
        total = ends[-1]
        pair_in = torch.empty(total, dtype=torch.int32, device=dev)
        pair_out = torch.empty(total, dtype=torch.int32, device=dev)
        if n_out:
            wp.launch(K.pair_block_fill_kernel, dim=(blocks, chunks), inputs=[wnbr, wcounts, wscan, rows, per,
                      int(positions)], outputs=[_wp(pair_in), _wp(pair_out), _wp(pos_out), _wp(pos_in)],
                      device=device)
    offsets = [0] + [int(e) for e in ends]
    if not positions:
        return PairList(pair_in, pair_out, offsets)
    return PairList(pair_in, pair_out, offsets, pos_out, pos_in)
