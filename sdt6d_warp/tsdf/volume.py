"""SparseTSDF: the block-hashed sparse TSDF volume (see the package docstring for the
conventions it follows)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from .. import _arrays
from ..hashmap import COORD_MAX, COORD_MIN, HashTableFullError, VoxelHashTable
from ..kernels import tsdf as _k
from .views import ViewBatch, first_array, load_views, scan_total


def _stream_for(device: str, kind: str):
    """Warp's stream of `device`, or torch's current stream when results go to CUDA torch."""
    return _arrays.stream_scope(device, kind == "torch")


# bytes a block costs per voxel: tsdf, weight and nearest observation, float32 each
_BYTES_PER_VOXEL = 12


class SparseTSDF:
    """A block-hashed sparse TSDF volume on one device.

    voxel_size: metres (> 0). block_resolution: L, voxels per block edge. trunc_voxels: tau in
    voxels. Blocks: tsdf, weight and nearest observation take 12 * L^3 bytes per block (6 KiB
    at L = 8), plus about 36 bytes of table and index. The block table starts with room for
    initial_blocks blocks (24 MiB at L = 8 for the default 1 << 12) and grows, by at least
    doubling and rehashing what it holds, whenever an integration needs more; max_blocks is the
    hard cap it never grows past (default: the most the int32 voxel index allows). An
    integration that would need more than max_blocks raises HashTableFullError before any voxel
    is written, and leaves the volume as it was. activation: "surface" activates the blocks
    holding a back-projected depth point (the paper's indicator I(b)); "band" also those the ray
    crosses within +-tau of the depth (as Open3D). pixel_stride: only every n-th pixel of each
    row and column activates blocks (Open3D uses 4); integration always uses every pixel.
    max_weight: cap of the per-voxel observation weight (inf: a plain running average).
    """

    def __init__(self, voxel_size: float, block_resolution: int = 8, trunc_voxels: float = 8.0,
                 max_blocks: int | None = None, device: Any = "cpu", activation: str = "surface",
                 pixel_stride: int = 1, max_weight: float = math.inf, initial_blocks: int = 1 << 12):
        voxel_size = float(voxel_size)
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size}")
        if int(block_resolution) != block_resolution or not 1 <= int(block_resolution) <= 32:
            raise ValueError(f"block_resolution must be an integer in 1..32, got {block_resolution}")
        if not (np.isfinite(trunc_voxels) and trunc_voxels > 0):
            raise ValueError(f"trunc_voxels must be positive, got {trunc_voxels}")
        L = int(block_resolution)
        index_limit = (2**31 - 1) // L ** 3  # blocks whose voxels an int32 index can address
        if max_blocks is None:
            max_blocks = index_limit
        if int(max_blocks) != max_blocks or int(max_blocks) <= 0:
            raise ValueError(f"max_blocks must be a positive integer or None, got {max_blocks}")
        if int(max_blocks) > index_limit:
            raise ValueError(f"max_blocks * block_resolution^3 = {int(max_blocks) * L ** 3} exceeds the int32 voxel "
                             f"index (max_blocks <= {index_limit} at block_resolution={L})")
        if int(initial_blocks) != initial_blocks or int(initial_blocks) <= 0:
            raise ValueError(f"initial_blocks must be a positive integer, got {initial_blocks}")
        if activation not in ("surface", "band"):
            raise ValueError(f"activation must be 'surface' or 'band', got {activation!r}")
        if int(pixel_stride) != pixel_stride or int(pixel_stride) < 1:
            raise ValueError(f"pixel_stride must be a positive integer, got {pixel_stride}")
        if not max_weight >= 1:
            raise ValueError(f"max_weight must be >= 1, got {max_weight}")
        _arrays.init_warp()
        self.device = _arrays.normalize_device(device)
        self.voxel_size = voxel_size
        self.block_resolution = L
        self.trunc_voxels = float(trunc_voxels)
        self.trunc = self.trunc_voxels * voxel_size
        self.block_size = L * voxel_size
        self.max_blocks = int(max_blocks)
        self.activation = activation
        self.pixel_stride = int(pixel_stride)
        self.max_weight = float(max_weight)

        dev = self.device
        self._range_errors = wp.zeros(1, dtype=wp.int32, device=dev)
        self._status = wp.zeros(3, dtype=wp.int32, device=dev)
        self._views = ViewBatch(dev)
        self._num_blocks = 0
        self._stamp = 0
        self._kind = "numpy"
        self._allocate(min(int(initial_blocks), self.max_blocks))

    def _allocate(self, capacity: int, keep: int = 0) -> None:
        """Storage for `capacity` blocks holding the first `keep` blocks of the current storage:
        their keys rehashed into a new table with the same dense indices, their voxels copied.
        Used to grow, and to drop the blocks a failed activation inserted (keep = the blocks
        before it)."""
        dev, L3 = self.device, self.block_resolution ** 3
        table = VoxelHashTable(capacity, device=dev)
        tsdf, weight, nearest = (wp.zeros(capacity * L3, dtype=wp.float32, device=dev) for _ in range(3))
        block_coords = wp.zeros(capacity, dtype=wp.vec3i, device=dev)
        if keep:
            keys = self.table.keys_by_index()[:keep]  # dense indices 0..keep-1, valid after an overflow too
            table.insert_keys_with_values(keys, wp.array(np.arange(keep, dtype=np.int32), device=dev))
            for new, old in ((tsdf, self._tsdf), (weight, self._weight), (nearest, self._nearest)):
                wp.copy(new, old, count=keep * L3)
            wp.copy(block_coords, self._block_coords, count=keep)
        self.table = table
        self._tsdf, self._weight, self._nearest = tsdf, weight, nearest
        self._block_coords = block_coords
        self._block_stamp = wp.full(capacity, value=-1, dtype=wp.int32, device=dev)
        self._slot_stamp = wp.full(table.capacity, value=-1, dtype=wp.int32, device=dev)
        self._range_errors.zero_()
        self.block_capacity = capacity

    @property
    def memory_bytes(self) -> int:
        """Device bytes the volume's block storage holds now (voxels, block table, block index)."""
        voxels = self.block_capacity * self.block_resolution ** 3 * _BYTES_PER_VOXEL
        table = self.table.capacity * (8 + 4 + 4)  # key, value, stamp per slot
        return voxels + table + self.block_capacity * (12 + 4)  # block coordinates and stamps

    # -- state ------------------------------------------------------------------------------
    @property
    def num_blocks(self) -> int:
        """Active blocks (no device read: the count is kept from the last activation)."""
        return self._num_blocks

    def reset(self) -> None:
        """Forget every block and observation; the grown storage is kept (only the used part is
        cleared)."""
        used = min(int(self.table.counter.numpy()[0]), self.block_capacity)
        n = used * self.block_resolution ** 3
        with wp.ScopedDevice(self.device):
            self.table.reset()
            if n:
                self._tsdf[:n].zero_()
                self._weight[:n].zero_()
                self._nearest[:n].zero_()
                self._block_stamp[:used].fill_(-1)
            self._slot_stamp.fill_(-1)
            self._range_errors.zero_()
        self._num_blocks = 0
        self._stamp = 0

    def block_coords(self, kind: str | None = None) -> Any:
        """(B, 3) int32 block coordinates of the active blocks, in dense-index order."""
        return _arrays.from_warp(wp.clone(self._block_coords[: self._num_blocks]), kind or self._kind)

    # -- integration ----------------------------------------------------------------------------
    def integrate(self, depth: Any, K: Any, T_w2c: Any, depth_scale: float | None = 1000.0,
                  depth_min: float = 0.0, depth_max: float = 3.0, mask: Any = None) -> None:
        """Fuse one depth image (H, W) seen with intrinsics K (3, 3) from world->camera T_w2c (4, 4).

        Open3D's semantics: the blocks this view touches are activated, then only those blocks are
        updated with this view. mask (H, W), optional: pixels where it is false or 0 are ignored.
        depth_scale: depth units per metre (Open3D's default 1000 reads uint16 millimetres; 1.0 or
        None for float metres, as a MultiViewSample holds).
        """
        self._integrate(depth, K, T_w2c, depth_scale, depth_min, depth_max, mask, single=True)

    def integrate_views(self, depths: Any, Ks: Any, Ts: Any, depth_scale: float | None = 1000.0,
                        depth_min: float = 0.0, depth_max: float = 3.0, masks: Any = None) -> None:
        """Fuse V views at once: a list of (H_i, W_i) depth images (sizes may differ) or one
        (V, H, W) array, Ks (V, 3, 3) or one shared (3, 3), Ts (V, 4, 4) world->camera.

        The paper's semantics: the blocks of every view are activated first, then every active
        voxel (including those of earlier calls) is updated with every view, in one launch.
        """
        self._integrate(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, single=False)

    def _integrate(self, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, single: bool) -> None:
        first = first_array(depths)
        kind = _arrays.array_kind(first)
        inputs = [first] + ([first_array(masks)] if masks is not None else [])
        with _arrays.torch_stream(self.device, *inputs):
            load_views(self._views, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks,
                        self.pixel_stride, single)
            self._stamp += 1
            self._activate(self._views)
            self._update(self._views, only_touched=single)
        self._kind = kind

    def _activation_inputs(self, views: ViewBatch) -> list:
        return [views.depth, views.pixel_offsets, views.run_offsets, views.widths, views.heights,
                views.K_inv, views.R_c2w, views.centre, views.num_views, self.pixel_stride,
                self.block_size, self.trunc, 1 if self.activation == "band" else 0]

    def _activate(self, views: ViewBatch) -> None:
        """Insert the blocks this call touches, growing the storage when they do not fit. Nothing
        but the block table is written here, so a failure can restore the volume as it was."""
        before = self._num_blocks
        used, failed, out_of_range = self._run_activation(views)
        if out_of_range:
            self._allocate(self.block_capacity, keep=before)
            raise ValueError(
                f"{out_of_range} depth samples fall outside the block grid's coordinate range "
                f"({COORD_MIN}..{COORD_MAX} blocks of {self.block_size:g} m per axis); check the extrinsics "
                f"(world->camera, metres) and depth_scale; the volume is unchanged"
            )
        if failed:
            needed = self._blocks_needed(views)
            if needed > self.max_blocks:
                self._allocate(self.block_capacity, keep=before)
                raise HashTableFullError(
                    f"SparseTSDF needs {needed} blocks but has max_blocks={self.max_blocks}; construct it with "
                    f"max_blocks >= {needed} (each block costs {_BYTES_PER_VOXEL * self.block_resolution ** 3} "
                    f"bytes); the volume is unchanged"
                )
            # at least doubling keeps the number of rehashes logarithmic in the final size
            self._allocate(min(self.max_blocks, max(needed, 2 * self.block_capacity)), keep=before)
            used, failed, out_of_range = self._run_activation(views)
            if failed or out_of_range:  # the capacity was counted for exactly these views
                raise RuntimeError(f"SparseTSDF: block activation failed after growing to {self.block_capacity} blocks")
        self._num_blocks = used
        t = self.table
        wp.launch(_k.gather_blocks, dim=t.capacity,
                  inputs=[t.table_keys, t.table_values, self._slot_stamp],
                  outputs=[self._block_coords, self._block_stamp], device=self.device)

    def _run_activation(self, views: ViewBatch) -> tuple[int, int, int]:
        """One activation launch into the current table; (blocks, failed insertions, samples off
        the key range) with one host read."""
        t = self.table
        if views.num_runs:
            wp.launch(_k.activate_blocks, dim=views.num_runs,
                      inputs=self._activation_inputs(views) + [self.block_capacity, self._stamp],
                      outputs=[t.table_keys, t.table_values, t.counter, self._slot_stamp, self._range_errors],
                      device=self.device)
        wp.launch(_k.read_status, dim=1, inputs=[t.counter, self._range_errors], outputs=[self._status],
                  device=self.device)
        used, failed, out_of_range = (int(v) for v in self._status.numpy())
        return used, failed, out_of_range

    def _blocks_needed(self, views: ViewBatch) -> int:
        """Distinct blocks the volume would hold after this call (after an overflow only): redo
        the activation into scratch tables, quadrupling them until one is large enough. The
        table's keys include those the failed activation inserted: they are this call's too."""
        keys = self.table.table_keys.numpy()
        resident = keys[keys != np.uint64(0xFFFFFFFFFFFFFFFF)]
        size = max(2 * self.block_capacity, 2 * resident.size, 16)
        while True:
            scratch = VoxelHashTable(size, device=self.device)
            scratch.insert_keys(wp.array(resident, dtype=wp.uint64, device=self.device))
            slot_stamp = wp.zeros(scratch.capacity, dtype=wp.int32, device=self.device)
            errors = wp.zeros(1, dtype=wp.int32, device=self.device)
            wp.launch(_k.activate_blocks, dim=views.num_runs,
                      inputs=self._activation_inputs(views) + [size, 1],
                      outputs=[scratch.table_keys, scratch.table_values, scratch.counter, slot_stamp, errors],
                      device=self.device)
            used, failed = (int(v) for v in scratch.counter.numpy())
            if not failed:
                return used
            size *= 4

    def _update(self, views: ViewBatch, only_touched: bool) -> None:
        L = self.block_resolution
        n = self._num_blocks * L * L * ((L + _k.SEGMENT - 1) // _k.SEGMENT)
        if n == 0:
            return
        wp.launch(_k.integrate_voxels, dim=n,
                  inputs=[views.depth, views.pixel_offsets, views.widths, views.heights, views.K, views.R_w2c,
                          views.t_w2c, views.num_views, self._block_coords, self._block_stamp,
                          1 if only_touched else 0, self._stamp, self.block_resolution, self.voxel_size,
                          self.trunc, self.max_weight],
                  outputs=[self._tsdf, self._weight, self._nearest], device=self.device)

    # -- read-out ------------------------------------------------------------------------------
    def voxels(self, min_weight: float = 1.0, kind: str | None = None):
        """(centres (M, 3) world metres, tsdf (M,), weight (M,)) of the voxels of active blocks with
        weight >= min_weight (min_weight=0 lists every voxel of every active block)."""
        kind = kind or self._kind
        with _stream_for(self.device, kind):
            centres, tsdf, weight, _ = self._observed(min_weight)
        return _arrays.from_warp(centres, kind), _arrays.from_warp(tsdf, kind), _arrays.from_warp(weight, kind)

    def nearest_observations(self, min_weight: float = 1.0, kind: str | None = None):
        """(M,) per voxel of voxels(min_weight), in its order: the observation nearest the surface,
        free space first (the smallest positive phi of any view, else the negative phi closest to
        zero; 0 for unobserved voxels). extract_point_cloud() finds its zero crossings."""
        kind = kind or self._kind
        with _stream_for(self.device, kind):
            nearest = self._observed(min_weight)[3]
        return _arrays.from_warp(nearest, kind)

    def _observed(self, min_weight: float):
        """Warp arrays (centres, tsdf, weight, nearest) of the voxels with weight >= min_weight."""
        from ..kernels import tsdf_extract as _x

        n = self._num_blocks * self.block_resolution ** 3
        counts = wp.empty(n, dtype=wp.int32, device=self.device)
        offsets = wp.empty(n, dtype=wp.int32, device=self.device)
        if n:
            wp.launch(_x.count_observed, dim=n, inputs=[self._weight, float(min_weight)], outputs=[counts])
        m = scan_total(counts, offsets)
        out = (wp.empty(m, dtype=wp.vec3, device=self.device),) + tuple(
            wp.empty(m, dtype=wp.float32, device=self.device) for _ in range(3))
        if m:
            wp.launch(_x.fill_observed, dim=n,
                      inputs=[self._tsdf, self._weight, self._nearest, self._block_coords, float(min_weight),
                              offsets, self.block_resolution, self.voxel_size],
                      outputs=list(out))
        return out

    def to_points_sdf(self, min_weight: float = 1.0, kind: str | None = None):
        """(M, 4) [x, y, z, phi] of the observed voxels: the paper's sparse representation P_sdf."""
        from ..kernels import tsdf_extract as _x

        kind = kind or self._kind
        with _stream_for(self.device, kind):
            centres, tsdf, _, _ = self._observed(min_weight)
            m = tsdf.shape[0]
            out = wp.empty((m, 4), dtype=wp.float32, device=self.device)
            if m:
                wp.launch(_x.join_points_sdf, dim=m, inputs=[centres, tsdf], outputs=[out])
        return _arrays.from_warp(out, kind)

    def extract_point_cloud(self, weight_threshold: float = 1.0, max_step: float = 2.5, kind: str | None = None,
                            field: str = "nearest"):
        """Surface points (N, 3) and unit normals (N, 3) at the zero crossings of a voxel field.

        field="nearest" (default) reads the voxels' nearest observations (nearest_observations(),
        see the module docstring: exact on clean multi-view depth, within half a voxel on the
        analytic tests); field="tsdf" reads Open3D's averaged TSDF (the zero set Open3D
        extracts, smoother under sensor noise but biased where views disagree about occlusion).

        A point lies on each edge between neighbouring voxels (also across block borders) whose
        nearest observations change sign, both with weight >= weight_threshold, where the two
        observed distances differ by at most max_step voxels (a larger jump is an occlusion edge,
        where one view's ray passes beside an object and the next voxel's into it; a surface seen
        at up to about 65 degrees from its normal stays below the default 2.5). Normals are the
        normalised gradient of that field and point to the free side.
        """
        if not (max_step > 0):
            raise ValueError(f"max_step must be a positive number of voxels, got {max_step}")
        fields = {"nearest": self._nearest, "tsdf": self._tsdf}
        if field not in fields:
            raise ValueError(f"field must be 'nearest' or 'tsdf', got {field!r}")
        from ..kernels import tsdf_extract as _x

        kind = kind or self._kind
        n = self._num_blocks * self.block_resolution ** 3
        t = self.table
        common = [fields[field], self._weight, t.table_keys, t.table_values, self._block_coords,
                  self.block_resolution]
        step = float(max_step) * self.voxel_size / self.trunc  # voxels -> phi
        with _stream_for(self.device, kind):
            counts = wp.empty(n, dtype=wp.int32, device=self.device)
            offsets = wp.empty(n, dtype=wp.int32, device=self.device)
            if n:
                wp.launch(_x.count_crossings, dim=n, inputs=common + [float(weight_threshold), step],
                          outputs=[counts])
            m = scan_total(counts, offsets)
            points = wp.empty(m, dtype=wp.vec3, device=self.device)
            normals = wp.empty(m, dtype=wp.vec3, device=self.device)
            if m:
                wp.launch(_x.fill_crossings, dim=n,
                          inputs=common + [self.voxel_size, float(weight_threshold), step, offsets],
                          outputs=[points, normals])
        return _arrays.from_warp(points, kind), _arrays.from_warp(normals, kind)
