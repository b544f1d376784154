"""VoxelHashTable: the host-side handle of the Warp hash table in kernels/hashmap.py.

Maps integer voxel coordinates (batch, x, y, z) to dense indices 0..M-1. The TSDF keeps its
blocks in one, the sparse engine its sites, the voxelizer its voxels. No torch import: inputs
and outputs follow sdt6d_warp._arrays (numpy, Warp or torch; same kind out).

Capacity: `max_entries` distinct keys; the table has the next power of two >= 2 * max_entries
slots, so linear probes stay short. Inserting more distinct keys raises HashTableFullError,
which says how many were needed; no key is ever dropped silently.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from . import _arrays
from .kernels import hashmap as K

# The one statement of the packable key range (from the key layout in kernels/hashmap.py):
# every structure keyed by the table (TSDF blocks, sparse sites, voxelizer sites, DBSCAN cells)
# checks its coordinates against these.
COORD_MIN = -int(K.COORD_OFFSET)
COORD_MAX = int(K.COORD_OFFSET) - 1
MAX_BATCH = int(K.BATCH_LIMIT) - 1


class HashTableFullError(RuntimeError):
    """Raised when a hash table would need more entries than it was given."""


def slots_for(max_entries: int) -> int:
    return 1 << max(4, int(2 * max(1, max_entries) - 1).bit_length())


class VoxelHashTable:
    """Hash table of (batch, x, y, z) int32 coordinates on one Warp device."""

    def __init__(self, max_entries: int, device: str = "cpu"):
        if int(max_entries) <= 0:
            raise ValueError(f"max_entries must be positive, got {max_entries}")
        _arrays.init_warp()
        self.device = _arrays.normalize_device(device)
        self.max_entries = int(max_entries)
        capacity = slots_for(self.max_entries)
        self.table_keys = wp.full(capacity, value=K.EMPTY_KEY, dtype=wp.uint64, device=self.device)
        self.table_values = wp.full(capacity, value=-1, dtype=wp.int32, device=self.device)
        # counter[0]: entries handed out; counter[1]: failed insertions (overflow)
        self.counter = wp.zeros(2, dtype=wp.int32, device=self.device)

    @property
    def capacity(self) -> int:
        return self.table_keys.shape[0]

    def __len__(self) -> int:
        return min(int(self.counter.numpy()[0]), self.max_entries)

    def reset(self) -> None:
        self.table_keys.fill_(K.EMPTY_KEY)
        self.table_values.fill_(-1)
        self.counter.zero_()

    # -- keys ---------------------------------------------------------------------------
    def pack(self, coords: Any, name: str = "coords") -> wp.array:
        """(N, 4) int32 coordinates -> (N,) uint64 keys on this table's device."""
        c = _arrays.to_warp(coords, wp.int32, self.device, name, shape=(None, 4))
        c = c.reshape((c.shape[0], 4)) if c.ndim == 2 else c
        keys = wp.empty(c.shape[0], dtype=wp.uint64, device=self.device)
        errors = wp.zeros(1, dtype=wp.int32, device=self.device)
        if c.shape[0]:
            wp.launch(K.pack_coords_kernel, dim=c.shape[0], inputs=[c], outputs=[keys, errors], device=self.device)
            if int(errors.numpy()[0]):
                raise ValueError(
                    f"{name}: {int(errors.numpy()[0])} rows outside the packable range "
                    f"(batch 0..{MAX_BATCH}, x/y/z {COORD_MIN}..{COORD_MAX})"
                )
        return keys

    def insert_keys(self, keys: wp.array) -> wp.array:
        """Insert packed keys (duplicates allowed); returns each key's slot. Raises when full."""
        slots = wp.empty(keys.shape[0], dtype=wp.int32, device=self.device)
        if keys.shape[0]:
            wp.launch(
                K.insert_keys_kernel, dim=keys.shape[0], inputs=[keys, self.max_entries],
                outputs=[self.table_keys, self.table_values, self.counter, slots], device=self.device,
            )
            self.check_overflow(keys)
        return slots

    def insert_keys_with_values(self, keys: wp.array, values: wp.array) -> None:
        """Insert distinct keys with given dense indices (a deterministic assignment)."""
        if keys.shape[0]:
            wp.launch(
                K.insert_keys_with_values_kernel, dim=keys.shape[0], inputs=[keys, values, self.max_entries],
                outputs=[self.table_keys, self.table_values, self.counter], device=self.device,
            )
            self.check_overflow(keys)

    def check_overflow(self, keys_tried: wp.array | None = None) -> None:
        """One host read of the counters; raises HashTableFullError after a failed insert."""
        used, failed = (int(v) for v in self.counter.numpy())
        if failed:
            needed = used
            if keys_tried is not None:
                resident = self.keys()
                needed = int(np.unique(np.concatenate([resident, keys_tried.numpy()])).size)
            raise HashTableFullError(
                f"hash table full: {needed} distinct entries needed, capacity is max_entries="
                f"{self.max_entries}; construct it with a larger max_entries"
            )

    def lookup_keys(self, keys: wp.array) -> wp.array:
        """Dense index of each packed key, -1 where absent."""
        out = wp.empty(keys.shape[0], dtype=wp.int32, device=self.device)
        if keys.shape[0]:
            wp.launch(
                K.lookup_keys_kernel, dim=keys.shape[0], inputs=[keys, self.table_keys, self.table_values],
                outputs=[out], device=self.device,
            )
        return out

    def keys(self) -> np.ndarray:
        """Resident keys in dense-index order (host numpy, uint64)."""
        return self.keys_by_index().numpy()

    def keys_by_index(self) -> wp.array:
        n = len(self)
        out = wp.full(n, value=K.EMPTY_KEY, dtype=wp.uint64, device=self.device)
        if n:
            wp.launch(
                K.gather_table_keys_kernel, dim=self.capacity, inputs=[self.table_keys, self.table_values],
                outputs=[out], device=self.device,
            )
        return out

    # -- coordinate front end (caller's array kind in and out) ------------------------------
    def insert(self, coords: Any) -> Any:
        """Insert (N, 4) coordinates; returns the dense index of each row (same kind as input)."""
        kind = _arrays.array_kind(coords)
        with _arrays.torch_stream(self.device, coords):
            keys = self.pack(coords)
            slots = self.insert_keys(keys)
            del slots
            out = self.lookup_keys(keys)
        return _arrays.from_warp(out, kind)

    def lookup(self, coords: Any) -> Any:
        """Dense index of each (N, 4) coordinate row, -1 for misses (same kind as input)."""
        kind = _arrays.array_kind(coords)
        with _arrays.torch_stream(self.device, coords):
            out = self.lookup_keys(self.pack(coords))
        return _arrays.from_warp(out, kind)

    def coords(self) -> np.ndarray:
        """Resident coordinates (M, 4) int32 in dense-index order."""
        keys = self.keys_by_index()
        out = wp.empty((keys.shape[0], 4), dtype=wp.int32, device=self.device)
        if keys.shape[0]:
            wp.launch(K.unpack_keys_kernel, dim=keys.shape[0], inputs=[keys], outputs=[out], device=self.device)
        return out.numpy()
