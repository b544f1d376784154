"""Sparse convolution as a torch.autograd.Function over a KernelMap, with a hand-written backward.

For a map with neighbour table nbr_out [N_out, K] and weights W (spconv's KRSC layout
[Cout, kD, kH, kW, Cin], W_k = W[:, k, :]^T of shape [Cin, Cout]):
  forward  Y[o]  = bias + sum_k X[nbr_out[o, k]] W_k
  dgrad    dX[i] = sum_k dY[nbr_in[i, k]] W_k^T          (the transposed map)
  wgrad    dW_k  = sum_o X[nbr_out[o, k]]^T dY[o]         (gather-gather)
An inverse conv runs the same three formulas with nbr_out and nbr_in swapped.

Algorithms (same results up to float rounding order; pick with `algo=` or set_default_algo;
their tuning sizes are conv_config.CONV_CONFIG's):
  gather_mm    the map's pairs grouped by offset: one Warp gather of all pair rows, one torch
               matmul per offset over exactly that offset's pairs, one Warp reduction per site
               (few launches, large buffers: the CUDA default).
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
import warp as wp
from torch.amp import custom_bwd, custom_fwd

from .. import _arrays
from ..kernels import sparse_conv as K
from . import conv_config
from .conv_config import ALGORITHMS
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


def _word_size(*tensors: torch.Tensor, largest: int = 256) -> int:
    """Bytes moved per element when copying rows between `tensors` (same row width): up to
    `largest` (256 or 64) on the CPU and 16 on CUDA (coalesced) where the rows allow it, else 4
    or 2. CUDA also needs every data address aligned to the word; the CPU only to the word's
    scalars (its words are arrays of int32 or int16, which x86 loads unaligned)."""
    t = tensors[0]
    row_bytes = t.shape[1] * t.element_size()
    if t.is_cuda:
        return next(size for size in (16, 4, 2)
                    if row_bytes % size == 0 and all(u.data_ptr() % size == 0 for u in tensors))
    return next(size for size in (256, 64, 16, 4, 2) if size <= largest and row_bytes % size == 0
                and all(u.data_ptr() % min(size, 4) == 0 for u in tensors))


_WORD = {256: K.vec64i, 64: K.vec16i, 16: wp.vec4i}


def _words(t: torch.Tensor, size: int) -> wp.array:
    """The rows of a contiguous 2-D tensor as a Warp array of raw words of `size` bytes."""
    t = t.detach()
    row_bytes = t.shape[1] * t.element_size()
    if size in _WORD:
        return wp.from_torch(t.view(torch.int32).view(t.shape[0], row_bytes // size, size // 4), dtype=_WORD[size])
    return wp.from_torch(t.view(torch.int32) if size == 4 else t.view(torch.int16))


_VECTOR = {(torch.float32, 64): K.vec64f, (torch.float32, 16): K.vec16f, (torch.float32, 4): wp.vec4f,
           (torch.float64, 4): wp.vec4d}


def _lane_count(t: torch.Tensor, *others: torch.Tensor, largest: int = 16) -> int:
    """Channels summed per element by the reduce / scatter kernels (64, 16, 4 or 1, at most
    `largest`): the widest vector that divides the channels (and, on CUDA, the data addresses)
    of every tensor involved; on the CPU the vectors are arrays of scalars, loaded unaligned."""
    cuda = _arrays.device_of(t).startswith("cuda")
    for lanes in ((4,) if cuda else (64, 16, 4)):
        align = lanes * t.element_size() if cuda else t.element_size()
        if lanes <= largest and (t.dtype, lanes) in _VECTOR and t.shape[-1] % lanes == 0 and all(
                u.dtype == t.dtype and u.data_ptr() % align == 0 for u in (t, *others)):
            return lanes
    return 1


def _lanes(t: torch.Tensor, lanes: int) -> wp.array:
    """A float tensor (rows, C) or a bias (C,) as Warp scalars or as vectors of `lanes` channels."""
    t = t.detach()
    if lanes > 1:
        return wp.from_torch(t.view(*t.shape[:-1], t.shape[-1] // lanes, lanes), dtype=_VECTOR[(t.dtype, lanes)])
    return wp.from_torch(t)


def _split(width: int, device: str) -> tuple[int, int]:
    """(threads per row, elements per thread): one element per thread on CUDA, a row on the CPU."""
    if device.startswith("cuda"):
        return max(1, width), 1
    return 1, max(1, width)


def gather_rows(x: torch.Tensor, idx: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """x[idx] with a zero row for idx == -1 (Warp kernel), into `out` when given."""
    if out is None:
        out = torch.empty((idx.shape[0], x.shape[1]), dtype=x.dtype, device=x.device)
    if out.numel():
        _PairChunks.gather(x, idx, out)(0, idx.shape[0])
    return out


def im2col(x: torch.Tensor, nbr: torch.Tensor, row0: int, rows: int) -> torch.Tensor:
    """[rows, K*C]: block k of row r is x[nbr[row0 + r, k]] (zeros where -1) (Warp kernel)."""
    kv = nbr.shape[1]
    out = torch.empty((rows, kv * x.shape[1]), dtype=x.dtype, device=x.device)
    if out.numel():
        size = _word_size(x, out, largest=64)
        src = _words(x, size)
        dst = _words(out.view(rows * kv, x.shape[1]), size)
        dst = dst.reshape((rows, kv * src.shape[1]))
        device = _arrays.device_of(x)
        threads, width = _split(src.shape[1], device)
        with _arrays.torch_stream(device, x):
            wp.launch(K.im2col_kernel, dim=(rows, kv, threads), inputs=[src, wp.from_torch(nbr), int(row0), width],
                      outputs=[dst], device=device)
    return out


def reduce_pairs(products: torch.Tensor, pos: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """out[o] = bias + sum_k products[pos[o, k]] in offset order, in the accumulation dtype."""
    acc = accum_dtype(products.dtype)
    n, c = pos.shape[0], products.shape[1]
    out = torch.empty((n, c), dtype=acc, device=products.device)
    if out.numel():
        b = bias.detach().to(acc).contiguous() if bias is not None else torch.zeros(c, dtype=acc, device=out.device)
        if products.shape[0] == 0:  # no pairs at all: a 1-row dummy keeps the launch valid
            products = torch.zeros((1, c), dtype=products.dtype, device=products.device)
        device = _arrays.device_of(products)
        lanes = _lane_count(out, products, b)
        threads, width = _split(c // lanes, device)
        with _arrays.torch_stream(device, products):
            wp.launch(K.reduce_pairs_kernel, dim=(n, threads),
                      inputs=[_lanes(products, lanes), wp.from_torch(pos), _lanes(b, lanes), int(bias is not None),
                              width], outputs=[_lanes(out, lanes)], device=device)
    return out


def scatter_add(acc: torch.Tensor, idx: torch.Tensor, src: torch.Tensor) -> None:
    """acc[idx[p]] += src[p] in place; idx must be distinct (the pairs of one offset)."""
    if src.numel():
        _PairChunks.scatter_add(acc, idx, src.contiguous())(0, src.shape[0])


class _PairChunks:
    """A gather or scatter-add kernel over pairs p0 .. p0 + count - 1 of a pair list and rows
    0 .. count - 1 of a fixed buffer, called as run(p0, count) once per chunk.

    On the CPU the launch is recorded once (wp.launch(record_cmd=True)) and each call only sets
    p0 and count: a plain wp.launch with its from_torch conversions costs ~40-90 us of host time,
    which the cache-sized chunks of the offset loop would multiply by thousands. On CUDA each
    call is an ordinary launch, one row per thread block, on torch's current stream.
    """

    def __init__(self, kernel, src: wp.array, idx: torch.Tensor, dst: wp.array, width_items: int,
                 like: torch.Tensor):
        self.kernel, self.src, self.idx, self.dst = kernel, src, wp.from_torch(idx), dst
        self.device, self.like = _arrays.device_of(like), like
        self.threads, self.width = _split(width_items, self.device)
        self.cmd = None
        if not self.device.startswith("cuda"):  # one thread block takes every row: rows = 2^31 - 1
            self.cmd = wp.launch(kernel, dim=(1, self.threads), inputs=[src, self.idx, 0, 0, 2**31 - 1, self.width],
                                 outputs=[dst], device=self.device, record_cmd=True)

    @classmethod
    def gather(cls, x: torch.Tensor, idx: torch.Tensor, out: torch.Tensor) -> "_PairChunks":
        """run(p0, count): out[:count] = x[idx[p0:p0 + count]], zero rows where idx is -1."""
        size = _word_size(x, out)
        dst = _words(out, size)
        return cls(K.gather_rows_kernel, _words(x, size), idx, dst, dst.shape[1], x)

    @classmethod
    def scatter_add(cls, acc: torch.Tensor, idx: torch.Tensor, src: torch.Tensor) -> "_PairChunks":
        """run(p0, count): acc[idx[p0 + p]] += src[p] for p < count (distinct targets)."""
        lanes = _lane_count(acc, src, largest=64)
        return cls(K.scatter_add_kernel, _lanes(src, lanes), idx, _lanes(acc, lanes), acc.shape[1] // lanes, acc)

    def __call__(self, p0: int, count: int) -> None:
        if count <= 0:
            return
        if self.cmd is not None:
            # plain ints into the recorded int32 params: no Warp type conversion per chunk
            self.cmd.set_param_at_index_from_ctype(2, p0)
            self.cmd.set_param_at_index_from_ctype(3, count)
            self.cmd.launch()
            return
        with _arrays.torch_stream(self.device, self.like):
            wp.launch(self.kernel, dim=(count, self.threads), inputs=[self.src, self.idx, int(p0), int(count), 1,
                                                                      self.width],
                      outputs=[self.dst], device=self.device)


def _offset_matmuls(a: torch.Tensor, w: torch.Tensor, offsets: list[int]) -> torch.Tensor:
    """Rows offsets[k]:offsets[k+1] of a times w[k], for every offset k."""
    out = torch.empty((a.shape[0], w.shape[2]), dtype=a.dtype, device=a.device)
    for k in range(w.shape[0]):
        s, e = offsets[k], offsets[k + 1]
        if e > s:
            torch.mm(a[s:e], w[k], out=out[s:e])
    return out


def _offset_wgrad(a: torch.Tensor, g: torch.Tensor, offsets: list[int], cin: int, cout: int) -> torch.Tensor:
    """dW_k = a_k^T g_k per offset, [K, Cin, Cout]; empty offsets give zeros."""
    kv = len(offsets) - 1
    out = torch.zeros((kv, cin, cout), dtype=a.dtype, device=a.device)
    for k in range(kv):
        s, e = offsets[k], offsets[k + 1]
        if e > s:
            torch.mm(a[s:e].t(), g[s:e], out=out[k])
    return out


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


def _forward_gather_mm(x, w3, bias, side):
    w_fwd = w3.permute(1, 2, 0).contiguous()  # [K, Cin, Cout]
    products = _offset_matmuls(gather_rows(x, side.gather_in), w_fwd, side.offsets)
    return reduce_pairs(products, side.pos_fwd, bias).to(x.dtype)


def _backward_gather_mm(x, w3, g, side, need_dx, need_dw):
    dx = dw = None
    g_pairs = gather_rows(g, side.gather_out)
    if need_dx:
        w_bwd = w3.permute(1, 0, 2).contiguous()  # [K, Cout, Cin]
        dx = reduce_pairs(_offset_matmuls(g_pairs, w_bwd, side.offsets), side.pos_bwd, None).to(x.dtype)
    if need_dw:
        dw = _offset_wgrad(gather_rows(x, side.gather_in), g_pairs, side.offsets, x.shape[1], g.shape[1])
    return dx, dw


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


_FORWARD = {"gather_mm": _forward_gather_mm, "offset_loop": _forward_offset_loop, "im2col": _forward_im2col,
            "warp_tiles": forward_warp_tiles}
_BACKWARD = {"gather_mm": _backward_gather_mm, "offset_loop": _backward_offset_loop, "im2col": _backward_im2col,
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
