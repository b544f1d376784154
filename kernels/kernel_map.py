"""Kernel-map construction for sparse convolution (bookkeeping only, no gradients).

A kernel map relates the input sites and the output sites of one convolution. It is stored as
two neighbour tables, both int32 with -1 for "no site":
  nbr_out[o, k]  the input row that reaches output o through kernel offset k
  nbr_in[i, k]   the output row that input i reaches through offset k
For every (input, offset) there is at most one output and vice versa, so both tables are filled
by plain stores, never by atomics on values, and the result does not depend on thread order.

Offsets follow spconv and torch.nn.Conv3d (cross-correlation, offset index k = (a*kH + b)*kW + c
for kernel position (a, b, c) along the x, y, z axes of the indices): input site i feeds output
o through offset (a, b, c) when i = o * stride - padding + (a, b, c) * dilation per axis. A
submanifold conv uses stride 1 and padding (kernel // 2) * dilation with output sites equal to
the input sites, which makes its centre offset the identity.

Threads take `offsets_per_thread` consecutive offsets: all of them on the CPU (whose backend
runs threads as a serial loop, so fewer, longer threads cost less), one on CUDA.

Strided maps run count-free: candidate output keys are inserted into a hash table sized by an
exact upper bound, the distinct keys are sorted (uint64 radix sort, so the output order is the
lexicographic (batch, x, y, z) order, independent of scheduling), and the sorted rank becomes
each output's row.
"""
import warp as wp

from .hashmap import EMPTY_KEY, gather_table_keys_kernel, hash_find, hash_insert, hash_lookup, pack_key, unpack_key

wp.set_module_options({"enable_backward": False})

# status[0]: entries taken (hash counter), status[1]: failed insertions, status[2]: sites out of
# the grid or batch range
STATUS_ENTRIES = wp.constant(0)
STATUS_OUT_OF_RANGE = wp.constant(2)


@wp.func
def offset_of(k: int, ksize: wp.vec3i) -> wp.vec3i:
    kz = k % ksize[2]
    ky = (k / ksize[2]) % ksize[1]
    kx = k / (ksize[2] * ksize[1])
    return wp.vec3i(kx, ky, kz)


@wp.kernel
def insert_sites_kernel(
    coords: wp.array2d(dtype=wp.int32),
    batch_size: int,
    shape: wp.vec3i,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    status: wp.array(dtype=wp.int32),
):
    """Insert site i with value i (its row). Duplicates show as fewer entries than rows."""
    i = wp.tid()
    b = coords[i, 0]
    x = coords[i, 1]
    y = coords[i, 2]
    z = coords[i, 3]
    if b < 0 or b >= batch_size or x < 0 or x >= shape[0] or y < 0 or y >= shape[1] or z < 0 or z >= shape[2]:
        wp.atomic_add(status, STATUS_OUT_OF_RANGE, 1)
        return
    slot = hash_insert(table_keys, table_values, status, coords.shape[0], pack_key(b, x, y, z))
    if slot >= 0:
        table_values[slot] = i


@wp.kernel
def subm_neighbors_kernel(
    coords: wp.array2d(dtype=wp.int32),
    ksize: wp.vec3i,
    dilation: wp.vec3i,
    offsets_per_thread: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    nbr_out: wp.array2d(dtype=wp.int32),
    nbr_in: wp.array2d(dtype=wp.int32),
):
    """Looks up only the offsets before the centre: a pair (o <- i, k) is also the pair
    (i <- o, K-1-k), so each thread fills four entries. Both tables start at -1."""
    o, chunk = wp.tid()
    kv = nbr_out.shape[1]
    half = kv / 2
    b = coords[o, 0]
    cx = coords[o, 1] - (ksize[0] / 2) * dilation[0]
    cy = coords[o, 2] - (ksize[1] / 2) * dilation[1]
    cz = coords[o, 3] - (ksize[2] / 2) * dilation[2]
    k0 = chunk * offsets_per_thread
    if k0 == 0:
        nbr_out[o, half] = o
        nbr_in[o, half] = o
    for k in range(k0, wp.min(k0 + offsets_per_thread, half)):
        off = offset_of(k, ksize)
        key = pack_key(b, cx + off[0] * dilation[0], cy + off[1] * dilation[1], cz + off[2] * dilation[2])
        i = hash_lookup(table_keys, table_values, key)
        if i >= 0:
            nbr_out[o, k] = i
            nbr_in[i, k] = o
            nbr_out[i, kv - 1 - k] = o
            nbr_in[o, kv - 1 - k] = i


@wp.func
def conv_output_site(c: int, k: int, stride: int, padding: int, dilation: int, out_size: int) -> int:
    """Output coordinate that input coordinate c reaches through kernel position k, or -1."""
    num = c + padding - k * dilation
    if num < 0 or num % stride != 0:
        return -1
    q = num / stride
    if q >= out_size:
        return -1
    return q


@wp.kernel
def conv_candidates_kernel(
    coords: wp.array2d(dtype=wp.int32),
    ksize: wp.vec3i,
    stride: wp.vec3i,
    padding: wp.vec3i,
    dilation: wp.vec3i,
    out_shape: wp.vec3i,
    max_entries: int,
    offsets_per_thread: int,
    out_keys: wp.array(dtype=wp.uint64),
    out_values: wp.array(dtype=wp.int32),
    out_status: wp.array(dtype=wp.int32),
):
    i, chunk = wp.tid()
    kv = ksize[0] * ksize[1] * ksize[2]
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, kv)):
        off = offset_of(k, ksize)
        qx = conv_output_site(coords[i, 1], off[0], stride[0], padding[0], dilation[0], out_shape[0])
        qy = conv_output_site(coords[i, 2], off[1], stride[1], padding[1], dilation[1], out_shape[1])
        qz = conv_output_site(coords[i, 3], off[2], stride[2], padding[2], dilation[2], out_shape[2])
        if qx >= 0 and qy >= 0 and qz >= 0:
            hash_insert(out_keys, out_values, out_status, max_entries, pack_key(coords[i, 0], qx, qy, qz))


@wp.kernel
def rank_sorted_keys_kernel(
    sorted_keys: wp.array(dtype=wp.uint64),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    out_coords: wp.array2d(dtype=wp.int32),
):
    """Give each distinct output key its rank in sorted order as its row."""
    r = wp.tid()
    key = sorted_keys[r]
    table_values[hash_find(table_keys, key)] = r
    c = unpack_key(key)
    out_coords[r, 0] = c[0]
    out_coords[r, 1] = c[1]
    out_coords[r, 2] = c[2]
    out_coords[r, 3] = c[3]


@wp.kernel
def conv_neighbors_kernel(
    out_coords: wp.array2d(dtype=wp.int32),
    ksize: wp.vec3i,
    stride: wp.vec3i,
    padding: wp.vec3i,
    dilation: wp.vec3i,
    offsets_per_thread: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    nbr_out: wp.array2d(dtype=wp.int32),
    nbr_in: wp.array2d(dtype=wp.int32),
):
    o, chunk = wp.tid()
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, nbr_out.shape[1])):
        off = offset_of(k, ksize)
        x = out_coords[o, 1] * stride[0] - padding[0] + off[0] * dilation[0]
        y = out_coords[o, 2] * stride[1] - padding[1] + off[1] * dilation[1]
        z = out_coords[o, 3] * stride[2] - padding[2] + off[2] * dilation[2]
        i = hash_lookup(table_keys, table_values, pack_key(out_coords[o, 0], x, y, z))
        nbr_out[o, k] = i
        if i >= 0:
            nbr_in[i, k] = o


@wp.kernel
def pair_flags_kernel(
    nbr_out: wp.array2d(dtype=wp.int32),
    offsets_per_thread: int,
    flags: wp.array(dtype=wp.int32),
):
    """Offset-major flags (k * N_out + o) of the valid (output, offset) entries, for the scan."""
    o, chunk = wp.tid()
    n = nbr_out.shape[0]
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, nbr_out.shape[1])):
        flags[k * n + o] = wp.where(nbr_out[o, k] >= 0, 1, 0)


@wp.kernel
def pair_fill_kernel(
    nbr_out: wp.array2d(dtype=wp.int32),
    scan: wp.array(dtype=wp.int32),
    offsets_per_thread: int,
    with_positions: int,
    pair_in: wp.array(dtype=wp.int32),
    pair_out: wp.array(dtype=wp.int32),
    pos_out: wp.array2d(dtype=wp.int32),
    pos_in: wp.array2d(dtype=wp.int32),
):
    """Compact the map into pairs grouped by offset, ascending output row within an offset."""
    o, chunk = wp.tid()
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, nbr_out.shape[1])):
        i = nbr_out[o, k]
        if i >= 0:
            p = scan[k * nbr_out.shape[0] + o] - 1
            pair_in[p] = i
            pair_out[p] = o
            if with_positions != 0:
                pos_out[o, k] = p
                pos_in[i, k] = p
        elif with_positions != 0:
            pos_out[o, k] = -1


__all__ = [
    "EMPTY_KEY", "gather_table_keys_kernel", "insert_sites_kernel", "subm_neighbors_kernel", "conv_candidates_kernel",
    "rank_sorted_keys_kernel", "conv_neighbors_kernel", "pair_flags_kernel", "pair_fill_kernel",
]
