"""Sparse convolution as a torch.autograd.Function over a KernelMap, with a hand-written backward.

For a map with neighbour table nbr_out [N_out, K] and weights W (spconv's KRSC layout
[Cout, kD, kH, kW, Cin], W_k = W[:, k, :]^T of shape [Cin, Cout]):
  forward  Y[o]  = bias + sum_k X[nbr_out[o, k]] W_k
  dgrad    dX[i] = sum_k dY[nbr_in[i, k]] W_k^T          (the transposed map)
  wgrad    dW_k  = sum_o X[nbr_out[o, k]]^T dY[o]         (gather-gather)
An inverse conv runs the same three formulas with nbr_out and nbr_in swapped.

Algorithms (same results up to float rounding order; pick with `algo=` or set_default_algo;
their tuning sizes are conv_config.CONV_CONFIG's):
  gather_mm    (conv_gather_mm.py) the map's pairs grouped by offset: one Warp gather of the
               pair rows, one torch matmul per offset over exactly that offset's pairs, one Warp
               reduction per site, in pieces of the pair list that keep the buffers under
               gather_mm_workspace_bytes (few launches, large buffers: the CUDA default).
  offset_loop  spconv's "Native" dataflow: per offset, gather its pairs, matmul, scatter-add into
               the outputs (distinct within an offset, so no atomics). On the CPU (its default)
               the output rows are cut into chunks of about cpu_chunk_bytes and all offsets run
               over one chunk before the next, through buffers of one piece, so that rows stay
               in the L2 cache; Warp launches are recorded once and replayed per piece.
  im2col       output-major: Warp builds [rows, K*Cin] (zeros where an offset is empty) in
               chunks, one torch matmul per chunk against W reshaped; no reduction step, but it
               multiplies the empty offsets too.
  warp_tiles   (conv_tiles.py) fused implicit GEMM in Warp tiles (kernels/sparse_tiles.py): rows gathered
               straight into tiles, products accumulated in float32 tiles, offsets empty for a
               whole tile skipped; dgrad the same on the transposed map, wgrad by a tile kernel
               over (offset, channel tiles, row-tile splits) whose partial sums are added in
               a fixed order.
               Meant for CUDA (cuBLASDx tiles); on the CPU it is correct but slow.
None of them uses float atomics: every sum runs in a fixed order, so results are bitwise identical
run to run (the deterministic mode is the only mode). Sums accumulate in float32 (float64
for float64 features); float16 / bfloat16 features are accepted on CUDA, and under
torch.autocast("cuda") features and weights are cast to the autocast dtype.
Warp kernels run on torch's current stream on the device of the features.
"""
from __future__ import annotations

import torch
from torch.amp import custom_bwd, custom_fwd

from . import conv_config
from .conv_config import ALGORITHMS
from .conv_gather_mm import backward_gather_mm, forward_gather_mm
from .conv_rows import _PairChunks, im2col
from .conv_tiles import accum_dtype, backward_warp_tiles, forward_warp_tiles
from .kernel_map import KernelMap


def set_default_algo(algo: str, device_type: str | None = None) -> None:
    """Choose the algorithm used when a call passes algo=None ('cpu', 'cuda' or both); the same
    as conv_config.configure(default_algo=...)."""
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}")
    conv_config.configure(default_algo={d: algo for d in ([device_type] if device_type else ["cpu", "cuda"])})


def default_algo(device: torch.device) -> str:
    return conv_config.current().default_algo["cuda" if device.type == "cuda" else "cpu"]


class _Side:
    """The tables of one direction of a map: neighbour tables and, on first use, pair roles."""

    def __init__(self, kmap: KernelMap, inverse: bool):
        self.kmap, self.inverse, self.subm = kmap, inverse, kmap.subm
        self.nbr_fwd = kmap.nbr_in if inverse else kmap.nbr_out  # output-major table of this conv
        self.nbr_bwd = kmap.nbr_out if inverse else kmap.nbr_in  # input-major table (dgrad)

    def __getattr__(self, name):
        # pair lists are built lazily: im2col and the warp_tiles forward never need them
        if name not in ("gather_in", "gather_out", "pos_fwd", "pos_bwd", "offsets"):
            raise AttributeError(name)
        pl, inv = self.kmap.pairs(positions=name.startswith("pos")), self.inverse
        self.gather_in = pl.pair_out if inv else pl.pair_in
        self.gather_out = pl.pair_in if inv else pl.pair_out
        self.offsets = pl.offsets
        if pl.pos_out is not None:
            self.pos_fwd = pl.pos_in if inv else pl.pos_out
            self.pos_bwd = pl.pos_out if inv else pl.pos_in
        return getattr(self, name)


def _segments(offsets):
    return [(k, offsets[k], offsets[k + 1]) for k in range(len(offsets) - 1) if offsets[k + 1] > offsets[k]]


def _pieces(side, centre: int, row_bytes: int, device: torch.device) -> tuple[list[tuple[int, int, int]], int]:
    """The offset loop's work as (offset, first pair, end pair) pieces in running order, and the
    most pairs in one piece (the buffer rows).

    On CUDA a piece is a whole offset. On the CPU the map's output rows are cut into chunks of
    about cpu_chunk_bytes of rows and every offset runs over one chunk before the next chunk
    starts (each offset's pairs are sorted by output row, so a chunk is a contiguous run of
    them): the buffers, the output rows the chunk adds into and, for sites in lexicographic
    order, the input rows it reads stay in the L2 cache, where sweeping whole offsets streamed
    all of them through memory 26 times. Every output row still receives its offsets in offset
    order, and the pieces depend only on the map and the row width, so results stay bitwise
    reproducible.
    """
    segments = [seg for seg in _segments(side.offsets) if seg[0] != centre]
    if device.type == "cuda" or not segments:
        return segments, max((e - s for _, s, e in segments), default=0)
    n_out = side.kmap.num_out
    cfg = conv_config.current()
    rows = max(cfg.cpu_chunk_min_rows, cfg.cpu_chunk_bytes // max(1, row_bytes))
    cache, key = side.kmap.cache, ("offset_loop", rows, centre)  # the map's own pieces
    if key not in cache:
        pair_out = side.kmap.pairs().pair_out  # output rows, ascending within each offset
        starts = torch.arange(0, n_out + rows, rows, dtype=torch.int32, device=pair_out.device).clamp_(max=n_out)
        cuts = torch.stack([torch.searchsorted(pair_out[s:e], starts) + s for _, s, e in segments]).tolist()
        pieces = [(k, cut[c], cut[c + 1]) for c in range(len(starts) - 1)
                  for (k, _, _), cut in zip(segments, cuts) if cut[c + 1] > cut[c]]
        cache[key] = pieces, max(e - s for _, s, e in pieces)
    return cache[key]


def _forward_offset_loop(x, w3, bias, side):
    cout, kv, cin = w3.shape
    w_fwd = w3.permute(1, 2, 0).contiguous()
    centre = kv // 2 if side.subm else -1
    acc_dtype = accum_dtype(x.dtype)
    # the submanifold centre offset is the identity: no gather, no scatter, the bias added in
    # the same pass
    if centre >= 0 and x.dtype == acc_dtype:
        acc = torch.mm(x, w_fwd[centre]) if bias is None else torch.addmm(bias.detach(), x, w_fwd[centre])
    else:
        if centre >= 0:
            acc = (x @ w_fwd[centre]).to(acc_dtype)
        else:
            acc = torch.zeros((side.nbr_fwd.shape[0], cout), dtype=acc_dtype, device=x.device)
        if bias is not None:
            acc += bias.detach().to(acc_dtype)
    pieces, rows = _pieces(side, centre, max(cin, cout) * x.element_size(), x.device)
    if not pieces:
        return acc.to(x.dtype)
    # one pair of buffers for all pieces: large fresh allocations cost page faults
    buf_in = torch.empty((rows, cin), dtype=x.dtype, device=x.device)
    buf_out = torch.empty((rows, cout), dtype=x.dtype, device=x.device)
    gather = _PairChunks.gather(x, side.gather_in, buf_in)
    scatter = _PairChunks.scatter_add(acc, side.gather_out, buf_out)
    w_k = w_fwd.unbind(0)  # views made once: indexing costs about a microsecond per piece
    for k, s, e in pieces:
        gather(s, e - s)
        torch.mm(buf_in[:e - s], w_k[k], out=buf_out[:e - s])
        scatter(s, e - s)
    return acc.to(x.dtype)


def _backward_offset_loop(x, w3, g, side, need_dx, need_dw):
    cout, kv, cin = w3.shape
    acc_dtype = accum_dtype(x.dtype)
    w_bwd = w3.permute(1, 0, 2).contiguous()
    centre = kv // 2 if side.subm else -1
    dw = torch.zeros((kv, cin, cout), dtype=x.dtype, device=x.device) if need_dw else None
    dx_acc = None
    if need_dx:
        dx_acc = (g @ w_bwd[centre]).to(acc_dtype) if centre >= 0 else torch.zeros(
            (x.shape[0], cin), dtype=acc_dtype, device=x.device)
    if need_dw and centre >= 0:
        torch.mm(x.t(), g, out=dw[centre])
    pieces, rows = _pieces(side, centre, max(cin, cout) * x.element_size(), x.device)
    if not pieces or not (need_dx or need_dw):
        return (dx_acc.to(x.dtype) if need_dx else None), dw
    buf_g = torch.empty((rows, cout), dtype=x.dtype, device=x.device)
    gather_g = _PairChunks.gather(g, side.gather_out, buf_g)
    if need_dw:
        buf_x = torch.empty((rows, cin), dtype=x.dtype, device=x.device)
        gather_x = _PairChunks.gather(x, side.gather_in, buf_x)
        started = [False] * kv
    if need_dx:
        buf_dx = torch.empty((rows, cin), dtype=x.dtype, device=x.device)
        scatter_dx = _PairChunks.scatter_add(dx_acc, side.gather_in, buf_dx)
    w_k = w_bwd.unbind(0)
    dw_k = dw.unbind(0) if need_dw else None
    for k, s, e in pieces:
        m = e - s
        gather_g(s, m)
        g_rows = buf_g[:m]
        if need_dw:  # dW_k sums its pieces in running order
            gather_x(s, m)
            if started[k]:
                dw_k[k].addmm_(buf_x[:m].t(), g_rows)
            else:
                torch.mm(buf_x[:m].t(), g_rows, out=dw_k[k])
                started[k] = True
        if need_dx:
            torch.mm(g_rows, w_k[k], out=buf_dx[:m])
            scatter_dx(s, m)
    return (dx_acc.to(x.dtype) if need_dx else None), dw


def _chunk_rows(cols: int, element_size: int) -> int:
    return max(1, conv_config.current().im2col_chunk_bytes // max(1, cols * element_size))


def _forward_im2col(x, w3, bias, side):
    cout, kv, cin = w3.shape
    n_out = side.nbr_fwd.shape[0]
    w_flat = w3.reshape(cout, kv * cin).t()  # [K*Cin, Cout]
    out = torch.empty((n_out, cout), dtype=x.dtype, device=x.device)
    step = _chunk_rows(kv * cin, x.element_size())
    for r0 in range(0, n_out, step):
        r1 = min(n_out, r0 + step)
        a = im2col(x, side.nbr_fwd, r0, r1 - r0)
        if bias is not None:
            torch.addmm(bias.to(x.dtype), a, w_flat, out=out[r0:r1])
        else:
            torch.mm(a, w_flat, out=out[r0:r1])
    return out


def _backward_im2col(x, w3, g, side, need_dx, need_dw):
    cout, kv, cin = w3.shape
    n_in, n_out = x.shape[0], g.shape[0]
    dx = dw = None
    if need_dx:
        w_back = w3.permute(1, 0, 2).reshape(kv * cout, cin)  # [K*Cout, Cin]
        dx = torch.empty_like(x)
        step = _chunk_rows(kv * cout, g.element_size())
        for r0 in range(0, n_in, step):
            r1 = min(n_in, r0 + step)
            torch.mm(im2col(g, side.nbr_bwd, r0, r1 - r0), w_back, out=dx[r0:r1])
    if need_dw:
        acc = torch.zeros((kv * cin, cout), dtype=x.dtype, device=x.device)
        step = _chunk_rows(kv * cin, x.element_size())
        for r0 in range(0, n_out, step):
            r1 = min(n_out, r0 + step)
            acc.addmm_(im2col(x, side.nbr_fwd, r0, r1 - r0).t(), g[r0:r1])
        dw = acc.view(kv, cin, cout)
    return dx, dw


_FORWARD = {"gather_mm": forward_gather_mm, "offset_loop": _forward_offset_loop, "im2col": _forward_im2col,
            "warp_tiles": forward_warp_tiles}
_BACKWARD = {"gather_mm": backward_gather_mm, "offset_loop": _backward_offset_loop, "im2col": _backward_im2col,
             "warp_tiles": backward_warp_tiles}


class SparseConvFunction(torch.autograd.Function):
    @staticmethod
    @custom_fwd(device_type="cuda")
    def forward(ctx, features, weight, bias, kmap: KernelMap, inverse: bool, algo: str):
        # dtypes were settled by sparse_conv(); autocast must not recast the pieces inside
        with torch.autocast("cuda", enabled=False):
            x = features.contiguous()
            side = _Side(kmap, inverse)
            out = _FORWARD[algo](x, weight.reshape(weight.shape[0], kmap.kernel_volume, weight.shape[-1]), bias, side)
        ctx.save_for_backward(x, weight)
        ctx.kmap, ctx.inverse, ctx.algo, ctx.has_bias = kmap, inverse, algo, bias is not None
        ctx.bias_dtype = bias.dtype if bias is not None else None
        return out

    @staticmethod
    @custom_bwd(device_type="cuda")
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        need_dx, need_dw, need_db = ctx.needs_input_grad[:3]
        with torch.autocast("cuda", enabled=False):
            g = grad_out.contiguous().to(x.dtype)
            side = _Side(ctx.kmap, ctx.inverse)
            w3 = weight.reshape(weight.shape[0], ctx.kmap.kernel_volume, weight.shape[-1])
            dx, dw = _BACKWARD[ctx.algo](x, w3, g, side, need_dx, need_dw)
            if dw is not None:
                dw = dw.permute(2, 0, 1).reshape(weight.shape).to(weight.dtype)
            db = None
            if need_db and ctx.has_bias:
                db = g.sum(0, dtype=accum_dtype(g.dtype)).to(ctx.bias_dtype)
        return dx, dw, db, None, None, None


def sparse_conv(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, kmap: KernelMap,
                inverse: bool = False, algo: str | None = None) -> torch.Tensor:
    """Output features of the conv given by `kmap` (its inverse when `inverse`).

    features (N_in, Cin) in the row order of the map's input sites (its output sites for an
    inverse conv); weight [Cout, kD, kH, kW, Cin]; bias (Cout,) or None.
    """
    if features.dim() != 2:
        raise ValueError(f"features must be (N, Cin), got shape {tuple(features.shape)}")
    if weight.dim() != 5:
        raise ValueError(f"weight must be [Cout, kD, kH, kW, Cin], got shape {tuple(weight.shape)}")
    if tuple(weight.shape[1:4]) != kmap.kernel_size:
        raise ValueError(f"weight kernel {tuple(weight.shape[1:4])} does not match the map's kernel_size "
                         f"{kmap.kernel_size}")
    n_expected = kmap.num_out if inverse else kmap.num_in
    if features.shape[0] != n_expected:
        raise ValueError(f"features has {features.shape[0]} rows but the kernel map expects {n_expected}")
    if features.shape[1] != weight.shape[-1]:
        raise ValueError(f"features has {features.shape[1]} channels, weight expects Cin={weight.shape[-1]}")
    if bias is not None and tuple(bias.shape) != (weight.shape[0],):
        raise ValueError(f"bias must have shape ({weight.shape[0]},), got {tuple(bias.shape)}")
    if kmap.nbr_out.device != features.device:
        raise ValueError(f"kernel map on {kmap.nbr_out.device} but features on {features.device}")
    if features.is_cuda and torch.is_autocast_enabled("cuda"):
        dtype = torch.get_autocast_dtype("cuda")
        features, weight = features.to(dtype), weight.to(dtype)
    if weight.dtype != features.dtype:
        raise ValueError(f"weight dtype {weight.dtype} differs from features dtype {features.dtype} "
                         "(cast one, or run under torch.autocast)")
    if features.dtype not in (torch.float32, torch.float64, torch.float16, torch.bfloat16):
        raise ValueError(f"features must be a floating dtype, got {features.dtype}")
    algo = default_algo(features.device) if algo is None else algo
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}")
    return SparseConvFunction.apply(features, weight, bias, kmap, bool(inverse), algo)
