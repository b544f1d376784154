"""Fused implicit-GEMM sparse convolution with Warp tiles (the "warp_tiles" algorithm).

One thread block computes a (TILE_M outputs x TILE_N channels) tile of
  Y[out_rows[r]] = sum_k X[nbr_t[k, r]] W_k
by gathering the rows of X straight into a tile (tile_load_indexed; a -1 neighbour reads as a
zero row) and accumulating tile_matmul products in a float32 tile, so no per-pair buffer is
ever written and no atomics are used. Offsets whose neighbours are all missing for the whole
tile are skipped through a per-(tile, offset) mask. The rows r are the outputs sorted by their
neighbour pattern (out_rows is that permutation, -1 padded), as in spconv's mask-sorted implicit
GEMM: on a 2 mm bin surface a 64-row tile then runs 14 of 27 offsets instead of 23.5 in site
order, against 11.6 neighbours per site.

Tile sizes are compile-time constants, so kernels are generated per size (each in its own
Warp module) and cached. On CUDA tile_matmul runs on cuBLASDx (tensor cores for float16 /
bfloat16); the CPU runs the same source with scalar tile loops (correct, not fast).
"""
from typing import Any

import warp as wp

_KERNELS: dict = {}


def implicit_gemm_kernel(tile_m: int, tile_n: int, tile_k: int, acc_dtype=wp.float32):
    """The kernel for one tile shape: launch_tiled over (row tiles, channel tiles)."""
    key = (tile_m, tile_n, tile_k, acc_dtype)
    if key not in _KERNELS:

        @wp.kernel(enable_backward=False, module="unique", module_options={"enable_backward": False})
        def implicit_gemm(
            x: wp.array2d(dtype=Any),
            w: wp.array3d(dtype=Any),
            nbr_t: wp.array2d(dtype=wp.int32),
            tile_mask: wp.array2d(dtype=wp.int32),
            out_rows: wp.array(dtype=wp.int32),
            out: wp.array2d(dtype=acc_dtype),
        ):
            i, j = wp.tid()
            acc = wp.tile_zeros(shape=(tile_m, tile_n), dtype=acc_dtype)
            for k in range(nbr_t.shape[0]):
                if tile_mask[i, k] != 0:
                    rows = wp.tile_load(nbr_t[k], shape=tile_m, offset=i * tile_m)
                    for c0 in range(0, x.shape[1], tile_k):
                        a = wp.tile_load_indexed(x, indices=rows, shape=(tile_m, tile_k), offset=(0, c0), axis=0)
                        b = wp.tile_load(w[k], shape=(tile_k, tile_n), offset=(c0, j * tile_n))
                        wp.tile_matmul(a, b, acc)
            dest = wp.tile_load(out_rows, shape=tile_m, offset=i * tile_m)
            wp.tile_store_indexed(out, indices=dest, t=acc, offset=(0, j * tile_n), axis=0)

        _KERNELS[key] = implicit_gemm
    return _KERNELS[key]


def wgrad_kernel(tile_m: int, tile_n: int, tile_k: int, acc_dtype=wp.float32):
    """dW_k = sum_o X[nbr_t[k, o]]^T dY[out_rows[o]] over the row tiles of one split:
    launch_tiled over (offsets, input x output channel tiles, splits); the partial sums of the
    splits are added afterwards in a fixed order, so the result is deterministic."""
    key = ("wgrad", tile_m, tile_n, tile_k, acc_dtype)
    if key not in _KERNELS:

        @wp.kernel(enable_backward=False, module="unique", module_options={"enable_backward": False})
        def wgrad(
            x: wp.array2d(dtype=Any),
            g: wp.array2d(dtype=Any),
            nbr_t: wp.array2d(dtype=wp.int32),
            tile_mask: wp.array2d(dtype=wp.int32),
            out_rows: wp.array(dtype=wp.int32),
            tiles_per_split: int,
            dw: wp.array4d(dtype=acc_dtype),
        ):
            k, channel_tile, split = wp.tid()
            co_tiles = (g.shape[1] + tile_n - 1) / tile_n
            ci = channel_tile / co_tiles
            co = channel_tile - ci * co_tiles
            acc = wp.tile_zeros(shape=(tile_k, tile_n), dtype=acc_dtype)
            t0 = split * tiles_per_split
            for t in range(t0, wp.min(t0 + tiles_per_split, tile_mask.shape[0])):
                if tile_mask[t, k] != 0:
                    rows = wp.tile_load(nbr_t[k], shape=tile_m, offset=t * tile_m)
                    a = wp.tile_load_indexed(x, indices=rows, shape=(tile_m, tile_k), offset=(0, ci * tile_k), axis=0)
                    dest = wp.tile_load(out_rows, shape=tile_m, offset=t * tile_m)
                    b = wp.tile_load_indexed(g, indices=dest, shape=(tile_m, tile_n), offset=(0, co * tile_n), axis=0)
                    wp.tile_matmul(wp.tile_transpose(a), b, acc)
            wp.tile_store(dw[split, k], acc, offset=(ci * tile_k, co * tile_n))

        _KERNELS[key] = wgrad
    return _KERNELS[key]
