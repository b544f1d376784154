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

Submanifold maps of sites in strictly ascending key order (the insert kernel counts descents)
read the z neighbours beside one hash hit from the adjacent rows instead of looking each up.
Pair lists are built count -> scan -> fill over blocks of output rows, one count per (block,
offset), so the scan stays small and the fill is sequential within a block.

Strided maps run count-free: candidate output keys are inserted into a hash table sized by an
exact upper bound, the distinct keys are sorted (uint64 radix sort, so the output order is the
lexicographic (batch, x, y, z) order, independent of scheduling), and the sorted rank becomes
each output's row.
"""
import warp as wp

from .hashmap import EMPTY_KEY, gather_table_keys_kernel, hash_find, hash_insert, hash_lookup, pack_key, unpack_key

wp.set_module_options({"enable_backward": False})

# status[0]: entries taken (hash counter), status[1]: failed insertions, status[2]: sites out of
# the grid or batch range, status[3]: rows whose key is not above the previous row's (0 = the sites
# come in strictly ascending (batch, x, y, z) order)
STATUS_ENTRIES = wp.constant(0)
STATUS_OUT_OF_RANGE = wp.constant(2)
STATUS_DESCENTS = wp.constant(3)


@wp.func
def offset_of(k: int, ksize: wp.vec3i) -> wp.vec3i:
    kz = k % ksize[2]
    ky = (k / ksize[2]) % ksize[1]
    kx = k / (ksize[2] * ksize[1])
    return wp.vec3i(kx, ky, kz)


@wp.func
def row_key(coords: wp.array2d(dtype=wp.int32), r: int) -> wp.uint64:
    return pack_key(coords[r, 0], coords[r, 1], coords[r, 2], coords[r, 3])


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
    key = pack_key(b, x, y, z)
    if i > 0:
        if row_key(coords, i - 1) >= key:
            wp.atomic_add(status, STATUS_DESCENTS, 1)
    slot = hash_insert(table_keys, table_values, status, coords.shape[0], key)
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
def record_subm_pair(
    o: int, i: int, k: int, nbr_out: wp.array2d(dtype=wp.int32), nbr_in: wp.array2d(dtype=wp.int32)
):
    kv = nbr_out.shape[1]
    nbr_out[o, k] = i
    nbr_in[i, k] = o
    nbr_out[i, kv - 1 - k] = o
    nbr_in[o, kv - 1 - k] = i


@wp.func
def row_if_key(coords: wp.array2d(dtype=wp.int32), r: int, key: wp.uint64) -> int:
    """r when row r holds `key`, else -1 (r may lie outside the rows)."""
    if r < 0 or r >= coords.shape[0]:
        return -1
    if row_key(coords, r) == key:
        return r
    return -1


@wp.kernel
def subm_neighbors_sorted_kernel(
    coords: wp.array2d(dtype=wp.int32),
    ksize: wp.vec3i,
    dilation: wp.vec3i,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    nbr_out: wp.array2d(dtype=wp.int32),
    nbr_in: wp.array2d(dtype=wp.int32),
):
    """subm_neighbors_kernel for sites in strictly ascending key order with z dilation 1 and
    ksize[2] == 3: sites z-1, z, z+1 of one (batch, x, y) column are then adjacent rows, so one
    hit in a column answers its neighbours by comparing the rows beside it, and the centre
    column's z-1 is row o-1 or absent. About 7.6 hash lookups per site instead of 13 on scans
    of surfaces; same table, same output."""
    o = wp.tid()
    kv = nbr_out.shape[1]
    half = kv / 2
    b = coords[o, 0]
    z = coords[o, 3]
    cx = coords[o, 1] - (ksize[0] / 2) * dilation[0]
    cy = coords[o, 2] - (ksize[1] / 2) * dilation[1]
    nbr_out[o, half] = o
    nbr_in[o, half] = o
    # columns (a, c) before the centre column, each with all three z offsets
    for col in range(half / 3):
        a = col / ksize[1]
        c = col % ksize[1]
        x = cx + a * dilation[0]
        y = cy + c * dilation[1]
        key_lo = pack_key(b, x, y, z - 1)
        key_mid = pack_key(b, x, y, z)
        key_hi = pack_key(b, x, y, z + 1)
        k = col * 3
        i_lo = int(-1)
        i_hi = int(-1)
        i_mid = hash_lookup(table_keys, table_values, key_mid)
        if i_mid >= 0:
            i_lo = row_if_key(coords, i_mid - 1, key_lo)
            i_hi = row_if_key(coords, i_mid + 1, key_hi)
            record_subm_pair(o, i_mid, k + 1, nbr_out, nbr_in)
        else:
            i_lo = hash_lookup(table_keys, table_values, key_lo)
            if i_lo >= 0:
                i_hi = row_if_key(coords, i_lo + 1, key_hi)
            else:
                i_hi = hash_lookup(table_keys, table_values, key_hi)
        if i_lo >= 0:
            record_subm_pair(o, i_lo, k, nbr_out, nbr_in)
        if i_hi >= 0:
            record_subm_pair(o, i_hi, k + 2, nbr_out, nbr_in)
    # the centre column's z-1
    i_prev = row_if_key(coords, o - 1, pack_key(b, coords[o, 1], coords[o, 2], z - 1))
    if i_prev >= 0:
        record_subm_pair(o, i_prev, half - 1, nbr_out, nbr_in)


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
def pair_block_count_kernel(
    nbr_out: wp.array2d(dtype=wp.int32),
    rows_per_block: int,
    offsets_per_thread: int,
    counts: wp.array(dtype=wp.int32),
):
    """Offset-major counts (k * blocks + b) of the valid entries of each block of output rows,
    for the scan. Scanning one count per block instead of one flag per entry keeps the scan
    small, and the fill below walks the same blocks in the same order."""
    blk, chunk = wp.tid()
    n = nbr_out.shape[0]
    blocks = counts.shape[0] / nbr_out.shape[1]
    o0 = blk * rows_per_block
    o1 = wp.min(o0 + rows_per_block, n)
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, nbr_out.shape[1])):
        c = int(0)
        for o in range(o0, o1):
            if nbr_out[o, k] >= 0:
                c += 1
        counts[k * blocks + blk] = c


@wp.kernel
def pair_block_fill_kernel(
    nbr_out: wp.array2d(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    scan: wp.array(dtype=wp.int32),
    rows_per_block: int,
    offsets_per_thread: int,
    with_positions: int,
    pair_in: wp.array(dtype=wp.int32),
    pair_out: wp.array(dtype=wp.int32),
    pos_out: wp.array2d(dtype=wp.int32),
    pos_in: wp.array2d(dtype=wp.int32),
):
    """Compact the map into pairs grouped by offset, ascending output row within an offset:
    each (block, offset) writes its pairs from the inclusive scan's end minus its count on."""
    blk, chunk = wp.tid()
    n = nbr_out.shape[0]
    blocks = counts.shape[0] / nbr_out.shape[1]
    o0 = blk * rows_per_block
    o1 = wp.min(o0 + rows_per_block, n)
    k0 = chunk * offsets_per_thread
    for k in range(k0, wp.min(k0 + offsets_per_thread, nbr_out.shape[1])):
        p = scan[k * blocks + blk] - counts[k * blocks + blk]
        for o in range(o0, o1):
            i = nbr_out[o, k]
            if i >= 0:
                pair_in[p] = i
                pair_out[p] = o
                if with_positions != 0:
                    pos_out[o, k] = p
                    pos_in[i, k] = p
                p += 1
            elif with_positions != 0:
                pos_out[o, k] = -1


__all__ = [
    "EMPTY_KEY", "gather_table_keys_kernel", "insert_sites_kernel", "subm_neighbors_kernel", "subm_neighbors_sorted_kernel",
    "conv_candidates_kernel",
    "rank_sorted_keys_kernel", "conv_neighbors_kernel", "pair_block_count_kernel",
    "pair_block_fill_kernel",
]
