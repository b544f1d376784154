"""Moving feature rows for the sparse convolution's algorithms (Warp kernels of kernels/sparse_conv.py).

gather_rows (pair operands), im2col (output-major operands), reduce_pairs (per-site sums of
per-pair products, in offset order, whole or one piece of the pair list at a time), scatter_add
(one offset's products into distinct sites) and _PairChunks (the recorded CPU launches of the
offset loop). Rows move as raw words (up to 256 bytes on the CPU, 16 on CUDA) or as vectors of
channels where the row width and alignment allow it; functional.py and conv_gather_mm.py build
the algorithms from these.
"""
from __future__ import annotations

import torch
import warp as wp

from .. import _arrays
from ..kernels import sparse_conv as K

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


def reduce_pairs(products: torch.Tensor, pos: torch.Tensor, bias: torch.Tensor | None, out: torch.Tensor,
                 piece: tuple[int, int, int, int] | None = None, accumulate: bool = False) -> torch.Tensor:
    """out[o] (+)= sum_k products[pos[o, k] - p0] in offset order, over the pairs p0 <= p < p1 of
    offsets k0 <= k < k1 (piece = (k0, k1, p0, p1); None: every pair of every offset). The sum
    starts from out[o] when `accumulate`, else from bias (or 0). out (N, C) has the accumulation
    dtype. Summing the pieces of a pair list in order gives bitwise the sum over the whole list."""
    n, c = pos.shape[0], out.shape[1]
    k0, k1, p0, p1 = piece if piece is not None else (0, pos.shape[1], 0, products.shape[0])
    if out.numel():
        acc = out.dtype
        b = bias.detach().to(acc).contiguous() if bias is not None else torch.zeros(c, dtype=acc, device=out.device)
        if products.shape[0] == 0:  # no pairs at all: a 1-row dummy keeps the launch valid
            products = torch.zeros((1, c), dtype=products.dtype, device=products.device)
        device = _arrays.device_of(products)
        lanes = _lane_count(out, products, b)
        threads, width = _split(c // lanes, device)
        with _arrays.torch_stream(device, products):
            wp.launch(K.reduce_pairs_kernel, dim=(n, threads),
                      inputs=[_lanes(products, lanes), wp.from_torch(pos), int(k0), int(k1), int(p0), int(p1),
                              _lanes(b, lanes), int(bias is not None), int(accumulate), width],
                      outputs=[_lanes(out, lanes)], device=device)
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
