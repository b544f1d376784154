"""The warp_tiles algorithm of sparse convolution: a fused implicit GEMM in Warp tiles
(kernels/sparse_tiles.py). Rows are gathered straight into tiles and products accumulated in
float32 tiles, offsets empty for a whole tile skipped; dgrad runs the same kernel on the
transposed map, wgrad a tile kernel over (offset, channel tiles, row-tile splits) whose partial
sums are added in a fixed order. Meant for CUDA (cuBLASDx tiles); on the CPU it is correct but
slow. The tile shape comes from conv_config; the row tables sorted by neighbour pattern are kept
in the kernel map's cache.
"""
from __future__ import annotations

import torch
import warp as wp

from .. import _arrays
from . import conv_config
from .kernel_map import KernelMap


def accum_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 sums for float64 features, float32 for every other dtype."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def tile_tables(kmap: KernelMap, nbr: torch.Tensor, tile_m: int):
    """Rows sorted by neighbour pattern for the warp_tiles kernel, all padded to whole tiles:
    (nbr_t [K, rows] of the sorted rows, mask [tiles, K] of offsets with any neighbour,
    out_rows [rows] the output row of each sorted row, -1 for padding)."""
    key = ("warp_tiles", nbr.data_ptr(), tile_m)  # the map's own tables, per direction and tile size
    cache = kmap.cache
    if key not in cache:
        n, kv = nbr.shape
        tiles = -(-n // tile_m)
        valid = nbr >= 0
        if kv <= 62:  # a pattern fits one int64: sort by it (stable, so ties keep site order)
            bits = (valid.long() << torch.arange(kv, device=nbr.device)).sum(1)
            order = torch.sort(bits, stable=True).indices.int()
        else:
            order = torch.arange(n, dtype=torch.int32, device=nbr.device)
        out_rows = torch.full((tiles * tile_m,), -1, dtype=torch.int32, device=nbr.device)
        out_rows[:n] = order
        padded = torch.full((tiles * tile_m, kv), -1, dtype=torch.int32, device=nbr.device)
        padded[:n] = nbr[order.long()]
        mask = (padded.view(tiles, tile_m, kv) >= 0).any(1).to(torch.int32).contiguous()
        cache[key] = (padded.t().contiguous(), mask, out_rows)
    return cache[key]


def _tile_size(channels: int) -> int:
    return 64 if channels > 32 else (32 if channels > 16 else 16)


def implicit_gemm(x: torch.Tensor, w: torch.Tensor, kmap: KernelMap, nbr: torch.Tensor) -> torch.Tensor:
    """Y[o] = sum_k x[nbr[o, k]] w[k] by the fused Warp tile kernel; w is [K, Cin, Cout]."""
    from ..kernels import sparse_tiles  # imported on use: compiling it is slow

    cfg = conv_config.current()
    tile_m = cfg.tile_m
    n, cout = nbr.shape[0], w.shape[2]
    acc = accum_dtype(x.dtype)
    out = torch.empty((n, cout), dtype=acc, device=x.device)
    if n == 0:
        return out
    nbr_t, mask, out_rows = tile_tables(kmap, nbr, tile_m)
    tile_n, tile_k = _tile_size(cout), min(cfg.tile_k_max, _tile_size(x.shape[1]))
    kernel = sparse_tiles.implicit_gemm_kernel(tile_m, tile_n, tile_k,
                                               wp.float64 if acc == torch.float64 else wp.float32)
    device = _arrays.device_of(x)
    with _arrays.torch_stream(device, x):
        wp.launch_tiled(kernel, dim=(mask.shape[0], -(-cout // tile_n)),
                        inputs=[wp.from_torch(x.detach()), wp.from_torch(w.detach()), wp.from_torch(nbr_t),
                                wp.from_torch(mask), wp.from_torch(out_rows)],
                        outputs=[wp.from_torch(out)], block_dim=cfg.tile_block_dim, device=device)
    return out


def implicit_wgrad(x: torch.Tensor, g: torch.Tensor, kmap: KernelMap, nbr: torch.Tensor) -> torch.Tensor:
    """dW [K, Cin, Cout] = sum_o x[nbr[o, k]]^T g[o] by the Warp tile kernel."""
    from ..kernels import sparse_tiles  # imported on use: compiling it is slow

    cfg = conv_config.current()
    tile_m = cfg.tile_m
    kv, cin, cout = nbr.shape[1], x.shape[1], g.shape[1]
    acc = accum_dtype(x.dtype)
    if nbr.shape[0] == 0:
        return torch.zeros((kv, cin, cout), dtype=acc, device=x.device)
    nbr_t, mask, out_rows = tile_tables(kmap, nbr, tile_m)
    tile_n, tile_k = _tile_size(cout), min(cfg.tile_k_max, _tile_size(cin))
    channel_tiles = -(-cin // tile_k) * -(-cout // tile_n)
    tiles = mask.shape[0]
    device = _arrays.device_of(x)
    splits = max(1, min(tiles, -(-cfg.tile_wgrad_blocks // (kv * channel_tiles))))
    per_split = -(-tiles // splits)
    splits = -(-tiles // per_split)
    partial = torch.empty((splits, kv, cin, cout), dtype=acc, device=x.device)
    kernel = sparse_tiles.wgrad_kernel(tile_m, tile_n, tile_k, wp.float64 if acc == torch.float64 else wp.float32)
    with _arrays.torch_stream(device, x):
        wp.launch_tiled(kernel, dim=(kv, channel_tiles, splits),
                        inputs=[wp.from_torch(x.detach()), wp.from_torch(g.detach()), wp.from_torch(nbr_t),
                                wp.from_torch(mask), wp.from_torch(out_rows), per_split],
                        outputs=[wp.from_torch(partial)], block_dim=cfg.tile_block_dim, device=device)
    return partial.sum(0) if splits > 1 else partial[0]


def forward_warp_tiles(x, w3, bias, side):
    out = implicit_gemm(x, w3.permute(1, 2, 0).contiguous(), side.kmap, side.nbr_fwd)
    if bias is not None:
        out += bias.detach().to(out.dtype)
    return out.to(x.dtype)


def backward_warp_tiles(x, w3, g, side, need_dx, need_dw):
    dx = dw = None
    if need_dx:
        dx = implicit_gemm(g, w3.permute(1, 0, 2).contiguous(), side.kmap, side.nbr_bwd).to(x.dtype)
    if need_dw:
        dw = implicit_wgrad(x, g, side.kmap, side.nbr_fwd)
    return dx, dw
