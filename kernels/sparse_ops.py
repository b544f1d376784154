"""Sort-and-segment kernels behind sdt6d_warp.sparse.ops (coarsen, lift, window partitioning).

The pattern: every element gets a uint64 grid key (`grid_key`, mixed radix over the grid's
batch, x, y, z extents, so the sort touches only the bits the grid needs), a stable radix sort
orders (key, row) pairs, `group_heads_kernel` marks where a new key starts,
an inclusive scan of the marks numbers the groups, and `group_fill_kernel` writes each row's
group id, each group's first sorted position and its unpacked coordinates. Groups come out in key
order and members in ascending row order, independent of thread scheduling.

Per-group reductions (`segment_mean_kernel`, `segment_max_kernel`) walk a group's members
sequentially in that order with float64 accumulation: deterministic on CPU and CUDA, no float
atomics. They are generic over float16/32/64 features; their gradients are written by hand in
the torch wrapper (mean: grad / count to every member; max: grad to the arg-max member).

Integer coordinates are divided with `floor_div` (toward minus infinity), never Warp's `//`,
which truncates toward zero.
"""
from typing import Any

import warp as wp

from .hashmap import hash_lookup, pack_key

wp.set_module_options({"enable_backward": False})


@wp.func
def floor_div(a: int, b: int) -> int:
    """floor(a / b) for b > 0 (Warp's `//` truncates toward zero)."""
    q = a // b
    if q * b > a:
        q = q - 1
    return q


@wp.func
def grid_key(b: int, x: int, y: int, z: int, dims: wp.vec3i) -> wp.uint64:
    """Mixed-radix key ((b X + x) Y + y) Z + z: lexicographic (batch, x, y, z) order in as few
    bits as the grid needs, so the radix sort runs only over those bits."""
    k = wp.uint64(b) * wp.uint64(dims[0]) + wp.uint64(x)
    k = k * wp.uint64(dims[1]) + wp.uint64(y)
    return k * wp.uint64(dims[2]) + wp.uint64(z)


@wp.func
def grid_unkey(key: wp.uint64, dims: wp.vec3i, lo: wp.vec3i) -> wp.vec4i:
    z = int(key % wp.uint64(dims[2]))
    k = key / wp.uint64(dims[2])
    y = int(k % wp.uint64(dims[1]))
    k = k / wp.uint64(dims[1])
    x = int(k % wp.uint64(dims[0]))
    b = int(k / wp.uint64(dims[0]))
    return wp.vec4i(b, x + lo[0], y + lo[1], z + lo[2])


@wp.kernel
def site_keys_kernel(
    indices: wp.array2d(dtype=wp.int32),
    batch_count: int,
    shift: wp.vec3i,
    divisor: wp.vec3i,
    lo: wp.vec3i,
    dims: wp.vec3i,
    keys: wp.array(dtype=wp.uint64),
    rows: wp.array(dtype=wp.int32),
    range_errors: wp.array(dtype=wp.int32),
):
    """Grid key of floor((v + shift) / divisor) - lo per site: its coarse parent or its window.
    Sites whose cell falls outside [0, dims) or whose batch is outside [0, batch_count) are counted."""
    i = wp.tid()
    b = indices[i, 0]
    x = floor_div(indices[i, 1] + shift[0], divisor[0]) - lo[0]
    y = floor_div(indices[i, 2] + shift[1], divisor[1]) - lo[1]
    z = floor_div(indices[i, 3] + shift[2], divisor[2]) - lo[2]
    rows[i] = i
    inside = b >= 0 and b < batch_count and x >= 0 and x < dims[0] and y >= 0 and y < dims[1] and z >= 0 and z < dims[2]
    if inside:
        keys[i] = grid_key(b, x, y, z, dims)
    else:
        keys[i] = wp.uint64(0)
        wp.atomic_add(range_errors, 0, 1)


@wp.kernel
def group_heads_kernel(sorted_keys: wp.array(dtype=wp.uint64), heads: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i == 0:
        heads[i] = 1
    elif sorted_keys[i] != sorted_keys[i - 1]:
        heads[i] = 1
    else:
        heads[i] = 0


@wp.kernel
def group_fill_kernel(
    sorted_keys: wp.array(dtype=wp.uint64),
    sorted_rows: wp.array(dtype=wp.int32),
    group_scan: wp.array(dtype=wp.int32),
    count: int,
    dims: wp.vec3i,
    lo: wp.vec3i,
    group_of_row: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    coords: wp.array2d(dtype=wp.int32),
):
    """group_of_row[row] = group; starts[g] = first sorted position of group g; starts[G] = count;
    coords[g] = the group's [batch, x, y, z] (grid key decoded, lo added back)."""
    i = wp.tid()
    g = group_scan[i] - 1
    group_of_row[sorted_rows[i]] = g
    head = i == 0
    if i > 0:
        head = group_scan[i - 1] != group_scan[i]
    if head:
        starts[g] = i
        c = grid_unkey(sorted_keys[i], dims, lo)
        coords[g, 0] = c[0]
        coords[g, 1] = c[1]
        coords[g, 2] = c[2]
        coords[g, 3] = c[3]
    if i == count - 1:
        starts[g + 1] = count


@wp.kernel
def segment_mean_kernel(
    values: wp.array2d(dtype=Any),
    sorted_rows: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
):
    g, c = wp.tid()
    begin = starts[g]
    end = starts[g + 1]
    acc = wp.float64(0.0)
    for k in range(begin, end):
        acc += wp.float64(values[sorted_rows[k], c])
    out[g, c] = out.dtype(acc / wp.float64(end - begin))


@wp.kernel
def segment_max_kernel(
    values: wp.array2d(dtype=Any),
    sorted_rows: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
    arg_max: wp.array2d(dtype=wp.int64),
):
    """Max per group and channel; ties and NaN-free groups keep the lowest row (first in order)."""
    g, c = wp.tid()
    begin = starts[g]
    end = starts[g + 1]
    best_row = sorted_rows[begin]
    best = values[best_row, c]
    for k in range(begin + 1, end):
        row = sorted_rows[k]
        v = values[row, c]
        if v > best:
            best = v
            best_row = row
    out[g, c] = best
    arg_max[g, c] = wp.int64(best_row)


for _dtype in (wp.float16, wp.float32, wp.float64):
    wp.overload(segment_mean_kernel, {"values": wp.array2d(dtype=_dtype), "out": wp.array2d(dtype=_dtype)})
    wp.overload(segment_max_kernel, {"values": wp.array2d(dtype=_dtype), "out": wp.array2d(dtype=_dtype)})


@wp.kernel
def lift_flags_kernel(
    fine_indices: wp.array2d(dtype=wp.int32),
    factor: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.uint8),
    parent: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
):
    """parent[i]: coarse index of fine voxel i's parent site (-1 if absent); flags[i]: parent is kept."""
    i = wp.tid()
    b = fine_indices[i, 0]
    x = floor_div(fine_indices[i, 1], factor)
    y = floor_div(fine_indices[i, 2], factor)
    z = floor_div(fine_indices[i, 3], factor)
    p = hash_lookup(table_keys, table_values, pack_key(b, x, y, z))
    parent[i] = p
    flags[i] = 0
    if p >= 0:
        if keep[p] != wp.uint8(0):
            flags[i] = 1


@wp.kernel
def compact_kernel(
    flags: wp.array(dtype=wp.int32),
    flag_scan: wp.array(dtype=wp.int32),
    parent: wp.array(dtype=wp.int32),
    selected: wp.array(dtype=wp.int64),
    selected_parent: wp.array(dtype=wp.int64),
):
    i = wp.tid()
    if flags[i] != 0:
        j = flag_scan[i] - 1
        selected[j] = wp.int64(i)
        selected_parent[j] = wp.int64(parent[i])
