"""Gather and reduce kernels of the sparse convolution (sdt6d_warp.sparse.functional).

The dense products run in torch (cuBLAS / the CPU BLAS); these kernels move rows around them:
  gather_rows_kernel  A[p] = X[idx[p]] (zero row where idx is -1): the per-pair operand
  im2col_kernel       A[r, k*C:(k+1)*C] = X[nbr[row0 + r, k]]: the output-major operand
  reduce_pairs_kernel Y[o] = bias + sum_k B[pos[o, k]]: sums the per-pair products of each site
                      in offset order, with no atomics, so results are bitwise reproducible
Feature rows are moved as raw 32- or 16-bit words, so one kernel serves float16, bfloat16,
float32 and float64 features. The reduction accumulates in float32 (float64 for float64).
Every overload is declared up front, so the module compiles once.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def gather_rows_kernel(src: wp.array2d(dtype=Any), idx: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=Any)):
    p, w = wp.tid()
    j = idx[p]
    if j >= 0:
        dst[p, w] = src[j, w]
    else:
        dst[p, w] = dst.dtype(0)


@wp.kernel
def im2col_kernel(
    src: wp.array2d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int32),
    row0: int,
    dst: wp.array2d(dtype=Any),
):
    r, k, w = wp.tid()
    j = nbr[row0 + r, k]
    col = k * src.shape[1] + w
    if j >= 0:
        dst[r, col] = src[j, w]
    else:
        dst[r, col] = dst.dtype(0)


@wp.kernel
def reduce_pairs_kernel(
    products: wp.array2d(dtype=Any),
    pos: wp.array2d(dtype=wp.int32),
    bias: wp.array(dtype=Any),
    has_bias: int,
    out: wp.array2d(dtype=Any),
):
    o, c = wp.tid()
    acc = out.dtype(0.0)
    if has_bias != 0:
        acc = bias[c]
    for k in range(pos.shape[1]):
        p = pos[o, k]
        if p >= 0:
            acc += out.dtype(products[p, c])
    out[o, c] = acc


for _word in (wp.int32, wp.int16):
    wp.overload(gather_rows_kernel, {"src": wp.array2d(dtype=_word), "dst": wp.array2d(dtype=_word)})
    wp.overload(im2col_kernel, {"src": wp.array2d(dtype=_word), "dst": wp.array2d(dtype=_word)})

for _prod, _acc in ((wp.float16, wp.float32), (wp.bfloat16, wp.float32), (wp.float32, wp.float32),
                    (wp.float64, wp.float64)):
    wp.overload(reduce_pairs_kernel, {"products": wp.array2d(dtype=_prod), "bias": wp.array(dtype=_acc),
                                      "out": wp.array2d(dtype=_acc)})
