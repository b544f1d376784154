"""The gather_mm algorithm of sparse convolution, in pieces of bounded workspace.

The map's pairs are grouped by kernel offset (KernelMap.pairs). For one piece of that list (a run
of consecutive offsets, or part of one offset that alone exceeds the budget) the input rows of its
pairs are gathered into one buffer, multiplied by each offset's weight (one torch matmul per
offset), and the products are added into each output site in offset order (reduce_pairs over the
piece). Pieces run in pair order, so every site sums its offsets in the same order as one piece
over the whole list would: the forward and dgrad results are bitwise those of the unchunked
algorithm; wgrad is too unless an offset is split (then its dW_k adds its parts in order).

The workspace, ConvConfig.gather_mm_workspace_bytes, bounds the pair buffers of one call: the
gathered rows and the products (forward), the gathered gradient, input rows and products (backward).
Unbounded, one 64-channel SubM layer of a 2 mm TSDF bin (13 M pairs) took about 3.3 GB per buffer,
the 1.25 mm bin about 8 GB. The buffers are allocated once per call and reused by every piece.
"""
from __future__ import annotations

import torch

from . import conv_config
from .conv_rows import gather_rows, reduce_pairs
from .conv_tiles import accum_dtype


def pieces(offsets: list[int], pair_bytes: int) -> list[tuple[int, int, int, int]]:
    """(k0, k1, p0, p1) pieces covering the pairs of `offsets` (offsets[k]..offsets[k+1] are the
    pairs of offset k) in order, each of at most workspace / pair_bytes pairs where one offset
    allows it: consecutive offsets are grouped, an offset larger than that is cut into runs."""
    budget = max(1, conv_config.current().gather_mm_workspace_bytes // max(1, pair_bytes))
    out: list[tuple[int, int, int, int]] = []
    k0 = p0 = None
    for k in range(len(offsets) - 1):
        s, e = offsets[k], offsets[k + 1]
        if e == s:
            continue
        if k0 is not None and e - p0 > budget:  # close the group before offset k
            out.append((k0, k, p0, s))
            k0 = None
        if e - s > budget:  # one offset alone over budget: runs of it
            out.extend((k, k + 1, r, min(r + budget, e)) for r in range(s, e, budget))
            continue
        if k0 is None:
            k0, p0 = k, s
    if k0 is not None:
        out.append((k0, len(offsets) - 1, p0, offsets[-1]))
    return out


def _piece_matmuls(a: torch.Tensor, w: torch.Tensor, offsets: list[int], piece, out: torch.Tensor) -> None:
    """out[p - p0] = a[p - p0] w[k] for the pairs p of each offset k of the piece."""
    k0, k1, p0, p1 = piece
    for k in range(k0, k1):
        s, e = max(offsets[k], p0), min(offsets[k + 1], p1)
        if e > s:
            torch.mm(a[s - p0:e - p0], w[k], out=out[s - p0:e - p0])


def _buffers(largest: int, widths: list[int], like: torch.Tensor) -> list[torch.Tensor]:
    return [torch.empty((largest, c), dtype=like.dtype, device=like.device) for c in widths]


def forward_gather_mm(x, w3, bias, side):
    cout, _, cin = w3.shape
    w_fwd = w3.permute(1, 2, 0).contiguous()  # [K, Cin, Cout]
    out = torch.empty((side.nbr_fwd.shape[0], cout), dtype=accum_dtype(x.dtype), device=x.device)
    plan = pieces(side.offsets, (cin + cout) * x.element_size())
    if not plan:  # no pairs: the bias alone
        return reduce_pairs(x[:0], side.pos_fwd, bias, out).to(x.dtype)
    rows_in, products = _buffers(max(p1 - p0 for _, _, p0, p1 in plan), [cin, cout], x)
    for i, piece in enumerate(plan):
        m = piece[3] - piece[2]
        gather_rows(x, side.gather_in[piece[2]:piece[3]], rows_in[:m])
        _piece_matmuls(rows_in, w_fwd, side.offsets, piece, products)
        reduce_pairs(products[:m], side.pos_fwd, bias, out, piece, accumulate=i > 0)
    return out.to(x.dtype)


def backward_gather_mm(x, w3, g, side, need_dx, need_dw):
    cout, kv, cin = w3.shape
    dx = dw = None
    if not (need_dx or need_dw):
        return dx, dw
    if need_dx:
        w_bwd = w3.permute(1, 0, 2).contiguous()  # [K, Cout, Cin]
        dx = torch.empty((x.shape[0], cin), dtype=accum_dtype(x.dtype), device=x.device)
    if need_dw:
        dw = torch.zeros((kv, cin, cout), dtype=x.dtype, device=x.device)
    plan = pieces(side.offsets, (cout + cin * (int(need_dx) + int(need_dw))) * x.element_size())
    if not plan:
        if need_dx:
            reduce_pairs(g[:0], side.pos_bwd, None, dx)
        return (dx.to(x.dtype) if need_dx else None), dw
    largest = max(p1 - p0 for _, _, p0, p1 in plan)
    (g_rows,) = _buffers(largest, [cout], g)
    x_rows = _buffers(largest, [cin], x)[0] if need_dw else None
    products = _buffers(largest, [cin], x)[0] if need_dx else None
    started = [False] * kv
    for i, piece in enumerate(plan):
        k0, k1, p0, p1 = piece
        m = p1 - p0
        gather_rows(g, side.gather_out[p0:p1], g_rows[:m])
        if need_dx:
            _piece_matmuls(g_rows, w_bwd, side.offsets, piece, products)
            reduce_pairs(products[:m], side.pos_bwd, None, dx, piece, accumulate=i > 0)
        if need_dw:
            gather_rows(x, side.gather_in[p0:p1], x_rows[:m])
            for k in range(k0, k1):  # dW_k = a_k^T g_k, its runs added in order
                s, e = max(side.offsets[k], p0) - p0, min(side.offsets[k + 1], p1) - p0
                if e > s:
                    if started[k]:
                        dw[k].addmm_(x_rows[s:e].t(), g_rows[s:e])
                    else:
                        torch.mm(x_rows[s:e].t(), g_rows[s:e], out=dw[k])
                        started[k] = True
    return (dx.to(x.dtype) if need_dx else None), dw
