"""Gather, scatter and reduce kernels of the sparse convolution (sdt6d_warp.sparse.functional).

The dense products run in torch (cuBLAS / the CPU BLAS); these kernels move rows around them:
  gather_rows_kernel   A[p] = X[idx[p]] (zero row where idx is -1): the per-pair operand
  im2col_kernel        A[r, k*C:(k+1)*C] = X[nbr[row0 + r, k]]: the output-major operand
  reduce_pairs_kernel  Y[o] = bias + sum_k B[pos[o, k]]: sums the per-pair products of each site
                       in offset order, over the whole pair list or one piece of it at a time
  scatter_add_kernel   Y[idx[p]] += B[p] for the pairs of ONE offset, whose targets are distinct,
                       so plain (non-atomic) adds are race-free; offsets run one after another
None uses float atomics, so results are bitwise reproducible. Feature rows are gathered as raw
words (256 or 64 bytes at a time on the CPU and 16 on CUDA where the row allows it, else 32 or
16 bits), so one kernel serves float16, bfloat16, float32 and float64; sums accumulate in
float32 (float64 for float64), 4, 16 or 64 channels at a time where the products already have
the accumulation dtype. On the CPU a whole 64-channel float32 row as one value is what lets the
compiler emit full-width vector loads, stores and adds: with 16-channel pieces in a loop of
run-time length the gather and scatter ran 1.5-2x slower.

The gather and scatter work on pairs p0 .. p0 + count - 1 of a pair list into rows
0 .. count - 1 of a buffer, so that a caller can walk one offset's pairs in cache-sized chunks
through one buffer. Each thread handles `width` consecutive words or channels of a row (the
gather and scatter: of `rows` consecutive rows): whole rows, all in one thread, on the CPU
(whose backend runs threads as a serial loop, so fewer, longer threads cost less); one element
on CUDA (coalesced). Every overload is declared up front, so the module compiles once.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

# 64- and 256-byte pieces of a row move as one value on the CPU, where the compiler turns them
# into wide copies
vec16i = wp.types.vector(length=16, dtype=wp.int32)
vec16f = wp.types.vector(length=16, dtype=wp.float32)
vec64i = wp.types.vector(length=64, dtype=wp.int32)
vec64f = wp.types.vector(length=64, dtype=wp.float32)


@wp.kernel
def gather_rows_kernel(
    src: wp.array2d(dtype=Any),
    idx: wp.array(dtype=wp.int32),
    p0: int,
    count: int,
    rows: int,
    width: int,
    dst: wp.array2d(dtype=Any),
):
    block, chunk = wp.tid()
    w0 = chunk * width
    w1 = wp.min(w0 + width, dst.shape[1])
    p_end = wp.min(block * rows + rows, count)
    if w1 - w0 == 1:  # one word per row (always on CUDA): no inner loop, which costs ~2x on short rows
        for p in range(block * rows, p_end):
            j = idx[p0 + p]
            if j >= 0:
                dst[p, w0] = src[j, w0]
            else:
                dst[p, w0] = dst.dtype(0)
        return
    for p in range(block * rows, p_end):
        j = idx[p0 + p]
        if j >= 0:
            for w in range(w0, w1):
                dst[p, w] = src[j, w]
        else:
            for w in range(w0, w1):
                dst[p, w] = dst.dtype(0)


@wp.kernel
def im2col_kernel(
    src: wp.array2d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int32),
    row0: int,
    width: int,
    dst: wp.array2d(dtype=Any),
):
    r, k, chunk = wp.tid()
    j = nbr[row0 + r, k]
    w0 = chunk * width
    w1 = wp.min(w0 + width, src.shape[1])
    col = k * src.shape[1]
    if j >= 0:
        for w in range(w0, w1):
            dst[r, col + w] = src[j, w]
    else:
        for w in range(w0, w1):
            dst[r, col + w] = dst.dtype(0)


@wp.kernel
def reduce_pairs_kernel(
    products: wp.array2d(dtype=Any),
    pos: wp.array2d(dtype=wp.int32),
    k0: int,
    k1: int,
    p0: int,
    p1: int,
    bias: wp.array(dtype=Any),
    has_bias: int,
    accumulate: int,
    width: int,
    out: wp.array2d(dtype=Any),
):
    # one piece of the pair list: offsets k0 .. k1 - 1, pairs p0 .. p1 - 1 (products[p - p0]);
    # a site's sum runs in offset order whether the pairs come in one piece or in several
    o, chunk = wp.tid()
    c0 = chunk * width
    for c in range(c0, wp.min(c0 + width, out.shape[1])):
        acc = out.dtype(0.0)
        if accumulate != 0:
            acc = out[o, c]
        elif has_bias != 0:
            acc = bias[c]
        for k in range(k0, k1):
            p = pos[o, k]
            if p >= p0 and p < p1:
                acc += out.dtype(products[p - p0, c])
        out[o, c] = acc


@wp.kernel
def scatter_add_kernel(
    src: wp.array2d(dtype=Any),
    idx: wp.array(dtype=wp.int32),
    p0: int,
    count: int,
    rows: int,
    width: int,
    dst: wp.array2d(dtype=Any),
):
    block, chunk = wp.tid()
    c0 = chunk * width
    c1 = wp.min(c0 + width, dst.shape[1])
    p_end = wp.min(block * rows + rows, count)
    if c1 - c0 == 1:  # one element per row (always on CUDA): no inner loop
        for p in range(block * rows, p_end):
            j = idx[p0 + p]
            dst[j, c0] = dst[j, c0] + dst.dtype(src[p, c0])
        return
    for p in range(block * rows, p_end):
        j = idx[p0 + p]
        for c in range(c0, c1):
            dst[j, c] = dst[j, c] + dst.dtype(src[p, c])


for _word in (vec64i, vec16i, wp.vec4i, wp.int32, wp.int16):
    wp.overload(gather_rows_kernel, {"src": wp.array2d(dtype=_word), "dst": wp.array2d(dtype=_word)})
for _word in (vec16i, wp.vec4i, wp.int32, wp.int16):
    wp.overload(im2col_kernel, {"src": wp.array2d(dtype=_word), "dst": wp.array2d(dtype=_word)})

for _prod, _acc in ((wp.float16, wp.float32), (wp.bfloat16, wp.float32), (wp.float32, wp.float32),
                    (wp.float64, wp.float64), (wp.vec4f, wp.vec4f), (wp.vec4d, wp.vec4d), (vec16f, vec16f)):
    wp.overload(reduce_pairs_kernel, {"products": wp.array2d(dtype=_prod), "bias": wp.array(dtype=_acc),
                                      "out": wp.array2d(dtype=_acc)})
    wp.overload(scatter_add_kernel, {"src": wp.array2d(dtype=_prod), "dst": wp.array2d(dtype=_acc)})
wp.overload(scatter_add_kernel, {"src": wp.array2d(dtype=vec64f), "dst": wp.array2d(dtype=vec64f)})
