"""Sparse convolution as a torch.autograd.Function over a KernelMap, with a hand-written backward.

For a map with neighbour table nbr_out [N_out, K] and weights W (spconv's KRSC layout
[Cout, kD, kH, kW, Cin], W_k = W[:, k, :]^T of shape [Cin, Cout]):
  forward  Y[o]  = bias + sum_k X[nbr_out[o, k]] W_k
  dgrad    dX[i] = sum_k dY[nbr_in[i, k]] W_k^T          (the transposed map)
  wgrad    dW_k  = sum_o X[nbr_out[o, k]]^T dY[o]         (gather-gather)
An inverse conv runs the same three formulas with nbr_out and nbr_in swapped.

Algorithms (same results up to float rounding order; pick with `algo=` or set_default_algo):
  gather_mm  the map's pairs grouped by offset: one Warp gather of all pair rows, one torch
             matmul per offset over exactly that offset's pairs, one Warp reduction per site.
  im2col     output-major: Warp builds [rows, K*Cin] (zeros where an offset is empty) in chunks,
             one torch matmul per chunk against W reshaped; no reduction step, but it multiplies
             the empty offsets too.
Neither uses float atomics: every sum runs in a fixed order, so results are bitwise identical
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
from .kernel_map import KernelMap

ALGORITHMS = ("gather_mm", "im2col")
_DEFAULT_ALGO = {"cpu": "gather_mm", "cuda": "gather_mm"}
# rows of an im2col chunk are capped so one chunk stays near this many bytes
IM2COL_CHUNK_BYTES = 1 << 27


def set_default_algo(algo: str, device_type: str | None = None) -> None:
    """Choose the algorithm used when a call passes algo=None ('cpu', 'cuda' or both)."""
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}")
    for d in ([device_type] if device_type else ["cpu", "cuda"]):
        _DEFAULT_ALGO[d] = algo


def default_algo(device: torch.device) -> str:
    return _DEFAULT_ALGO["cuda" if device.type == "cuda" else "cpu"]


def _accum_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _words(t: torch.Tensor) -> torch.Tensor:
    """View the rows of a contiguous 2-D tensor as 32-bit (or 16-bit) words."""
    row_bytes = t.shape[1] * t.element_size()
    return t.view(torch.int32) if row_bytes % 4 == 0 else t.view(torch.int16)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x[idx] with a zero row for idx == -1 (Warp kernel)."""
    out = torch.empty((idx.shape[0], x.shape[1]), dtype=x.dtype, device=x.device)
    if out.numel():
        src, dst = _words(x), _words(out)
        device = _arrays.device_of(x)
        with _arrays.torch_stream(device, x):
            wp.launch(K.gather_rows_kernel, dim=dst.shape, inputs=[wp.from_torch(src), wp.from_torch(idx)],
                      outputs=[wp.from_torch(dst)], device=device)
    return out


def im2col(x: torch.Tensor, nbr: torch.Tensor, row0: int, rows: int) -> torch.Tensor:
    """[rows, K*C]: block k of row r is x[nbr[row0 + r, k]] (zeros where -1) (Warp kernel)."""
    kv = nbr.shape[1]
    out = torch.empty((rows, kv * x.shape[1]), dtype=x.dtype, device=x.device)
    if out.numel():
        src = _words(x)
        dst = out.view(rows * kv, x.shape[1])
        dst = _words(dst).view(rows, kv * src.shape[1])
        device = _arrays.device_of(x)
        with _arrays.torch_stream(device, x):
            wp.launch(K.im2col_kernel, dim=(rows, kv, src.shape[1]),
                      inputs=[wp.from_torch(src), wp.from_torch(nbr), int(row0)], outputs=[wp.from_torch(dst)],
                      device=device)
    return out


def reduce_pairs(products: torch.Tensor, pos: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """out[o] = bias + sum_k products[pos[o, k]] in offset order, in the accumulation dtype."""
    acc = _accum_dtype(products.dtype)
    n, c = pos.shape[0], products.shape[1]
    out = torch.empty((n, c), dtype=acc, device=products.device)
    if out.numel():
        b = bias.detach().to(acc).contiguous() if bias is not None else torch.zeros(1, dtype=acc, device=out.device)
        if products.shape[0] == 0:  # no pairs at all: a 1-row dummy keeps the launch valid
            products = torch.zeros((1, c), dtype=products.dtype, device=products.device)
        device = _arrays.device_of(products)
        with _arrays.torch_stream(device, products):
            wp.launch(K.reduce_pairs_kernel, dim=(n, c),
                      inputs=[wp.from_torch(products), wp.from_torch(pos), wp.from_torch(b), int(bias is not None)],
                      outputs=[wp.from_torch(out)], device=device)
    return out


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
    """The tables of one direction of a map: rows written, their neighbour table, pair roles."""

    def __init__(self, kmap: KernelMap, inverse: bool, need_pairs: bool):
        self.nbr_fwd = kmap.nbr_in if inverse else kmap.nbr_out  # output-major table of this conv
        self.nbr_bwd = kmap.nbr_out if inverse else kmap.nbr_in  # input-major table (dgrad)
        if need_pairs:
            pl = kmap.pairs()
            self.gather_in = pl.pair_out if inverse else pl.pair_in
            self.gather_out = pl.pair_in if inverse else pl.pair_out
            self.pos_fwd = pl.pos_in if inverse else pl.pos_out
            self.pos_bwd = pl.pos_out if inverse else pl.pos_in
            self.offsets = pl.offsets


def _chunk_rows(cols: int, element_size: int) -> int:
    return max(1, IM2COL_CHUNK_BYTES // max(1, cols * element_size))


class SparseConvFunction(torch.autograd.Function):
    @staticmethod
    @custom_fwd(device_type="cuda")
    def forward(ctx, features, weight, bias, kmap: KernelMap, inverse: bool, algo: str):
        # dtypes were settled by sparse_conv(); autocast must not recast the pieces inside
        with torch.autocast("cuda", enabled=False):
            return SparseConvFunction._forward(ctx, features, weight, bias, kmap, inverse, algo)

    @staticmethod
    def _forward(ctx, features, weight, bias, kmap: KernelMap, inverse: bool, algo: str):
        cout, cin = weight.shape[0], weight.shape[-1]
        kv = kmap.kernel_volume
        side = _Side(kmap, inverse, algo == "gather_mm")
        x = features.contiguous()
        w3 = weight.reshape(cout, kv, cin)
        if algo == "gather_mm":
            w_fwd = w3.permute(1, 2, 0).contiguous()  # [K, Cin, Cout]
            products = _offset_matmuls(gather_rows(x, side.gather_in), w_fwd, side.offsets)
            out = reduce_pairs(products, side.pos_fwd, bias).to(x.dtype)
        else:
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
        ctx.save_for_backward(x, weight)
        ctx.kmap, ctx.inverse, ctx.algo, ctx.has_bias = kmap, inverse, algo, bias is not None
        ctx.bias_dtype = bias.dtype if bias is not None else None
        return out

    @staticmethod
    @custom_bwd(device_type="cuda")
    def backward(ctx, grad_out):
        with torch.autocast("cuda", enabled=False):
            return SparseConvFunction._backward(ctx, grad_out)

    @staticmethod
    def _backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        kmap, algo = ctx.kmap, ctx.algo
        cout, cin = weight.shape[0], weight.shape[-1]
        kv = kmap.kernel_volume
        side = _Side(kmap, ctx.inverse, algo == "gather_mm")
        g = grad_out.contiguous().to(x.dtype)
        w3 = weight.reshape(cout, kv, cin)
        need_dx, need_dw, need_db = ctx.needs_input_grad[:3]
        dx = dw = db = None
        if algo == "gather_mm":
            g_pairs = gather_rows(g, side.gather_out)
            if need_dx:
                w_bwd = w3.permute(1, 0, 2).contiguous()  # [K, Cout, Cin]
                dx = reduce_pairs(_offset_matmuls(g_pairs, w_bwd, side.offsets), side.pos_bwd, None).to(x.dtype)
            if need_dw:
                x_pairs = gather_rows(x, side.gather_in)
                dw = _offset_wgrad(x_pairs, g_pairs, side.offsets, cin, cout)  # [K, Cin, Cout]
        else:
            n_in, n_out = x.shape[0], g.shape[0]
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
        if dw is not None:
            dw = dw.permute(2, 0, 1).reshape(weight.shape).to(weight.dtype)
        if need_db and ctx.has_bias:
            db = g.sum(0, dtype=_accum_dtype(g.dtype)).to(ctx.bias_dtype)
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
