"""Open-addressing hash table of 64-bit voxel keys, shared by the TSDF block grid, the sparse
tensor engine and the voxelizer.

Layout: `table_keys` (uint64, EMPTY_KEY where free) and `table_values` (int32, the dense index
of the key, -1 where free), both of `capacity` slots, capacity a power of two. Insertion is a
linear probe with atomic CAS, so it is safe for many threads inserting the same key at once;
the thread whose CAS wins takes the next dense index from an atomic counter. A probe that finds
no free slot, or a counter that runs past `max_entries`, raises the overflow flag instead of
dropping the key, and the host wrapper turns that flag into an exception.

Key packing: batch in the top 10 bits, then x, y, z as 18-bit two's-complement-free offsets
(coordinate + 2^17), so signed coordinates in [-131072, 131071] and batches 0..1023 pack into
one uint64 whose unsigned order is (batch, x, y, z) lexicographic.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})

EMPTY_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
COORD_BITS = wp.constant(18)
COORD_OFFSET = wp.constant(131072)  # 2^17
COORD_MASK = wp.constant(wp.uint64(0x3FFFF))
BATCH_LIMIT = wp.constant(1024)


@wp.func
def coords_in_range(b: int, x: int, y: int, z: int) -> bool:
    lo = -COORD_OFFSET
    hi = COORD_OFFSET - 1
    return b >= 0 and b < BATCH_LIMIT and x >= lo and x <= hi and y >= lo and y <= hi and z >= lo and z <= hi


@wp.func
def pack_key(b: int, x: int, y: int, z: int) -> wp.uint64:
    kb = wp.uint64(b)
    kx = wp.uint64(x + COORD_OFFSET)
    ky = wp.uint64(y + COORD_OFFSET)
    kz = wp.uint64(z + COORD_OFFSET)
    return (kb << wp.uint64(54)) | (kx << wp.uint64(36)) | (ky << wp.uint64(18)) | kz


@wp.func
def unpack_key(key: wp.uint64) -> wp.vec4i:
    b = int(key >> wp.uint64(54))
    x = int((key >> wp.uint64(36)) & COORD_MASK) - COORD_OFFSET
    y = int((key >> wp.uint64(18)) & COORD_MASK) - COORD_OFFSET
    z = int(key & COORD_MASK) - COORD_OFFSET
    return wp.vec4i(b, x, y, z)


@wp.func
def hash_slot(key: wp.uint64, capacity: int) -> int:
    # splitmix64 finaliser: neighbouring voxels land far apart, keeping linear probes short
    h = key
    h = (h ^ (h >> wp.uint64(30))) * wp.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> wp.uint64(27))) * wp.uint64(0x94D049BB133111EB)
    h = h ^ (h >> wp.uint64(31))
    return int(h & wp.uint64(capacity - 1))


@wp.func
def hash_insert(
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    max_entries: int,
    key: wp.uint64,
) -> int:
    """Insert `key`; returns its slot, or -1 (overflow flag counter[1] raised) when full."""
    capacity = table_keys.shape[0]
    slot = hash_slot(key, capacity)
    for _probe in range(capacity):
        prev = wp.atomic_cas(table_keys, slot, EMPTY_KEY, key)
        if prev == EMPTY_KEY:
            index = wp.atomic_add(counter, 0, 1)
            if index >= max_entries:
                wp.atomic_add(counter, 1, 1)
                table_values[slot] = -1
                return -1
            table_values[slot] = index
            return slot
        if prev == key:
            return slot
        slot = (slot + 1) & (capacity - 1)
    wp.atomic_add(counter, 1, 1)
    return -1


@wp.func
def hash_find(table_keys: wp.array(dtype=wp.uint64), key: wp.uint64) -> int:
    """Slot of `key`, or -1 when absent. Valid only after all insertions have finished."""
    capacity = table_keys.shape[0]
    slot = hash_slot(key, capacity)
    for _probe in range(capacity):
        k = table_keys[slot]
        if k == key:
            return slot
        if k == EMPTY_KEY:
            return -1
        slot = (slot + 1) & (capacity - 1)
    return -1


@wp.func
def hash_lookup(table_keys: wp.array(dtype=wp.uint64), table_values: wp.array(dtype=wp.int32), key: wp.uint64) -> int:
    """Dense index of `key`, or -1 when absent."""
    slot = hash_find(table_keys, key)
    if slot < 0:
        return -1
    return table_values[slot]


@wp.kernel
def pack_coords_kernel(
    coords: wp.array2d(dtype=wp.int32),
    keys: wp.array(dtype=wp.uint64),
    range_errors: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    b = coords[i, 0]
    x = coords[i, 1]
    y = coords[i, 2]
    z = coords[i, 3]
    if coords_in_range(b, x, y, z):
        keys[i] = pack_key(b, x, y, z)
    else:
        keys[i] = EMPTY_KEY
        wp.atomic_add(range_errors, 0, 1)


@wp.kernel
def unpack_keys_kernel(keys: wp.array(dtype=wp.uint64), coords: wp.array2d(dtype=wp.int32)):
    i = wp.tid()
    c = unpack_key(keys[i])
    coords[i, 0] = c[0]
    coords[i, 1] = c[1]
    coords[i, 2] = c[2]
    coords[i, 3] = c[3]


@wp.kernel
def insert_keys_kernel(
    keys: wp.array(dtype=wp.uint64),
    max_entries: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    slots: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    slots[i] = hash_insert(table_keys, table_values, counter, max_entries, keys[i])


@wp.kernel
def insert_keys_with_values_kernel(
    keys: wp.array(dtype=wp.uint64),
    values: wp.array(dtype=wp.int32),
    max_entries: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
):
    """Insert distinct keys with caller-chosen dense indices (e.g. their sorted order), which
    makes the key -> index assignment independent of thread scheduling."""
    i = wp.tid()
    slot = hash_insert(table_keys, table_values, counter, max_entries, keys[i])
    if slot >= 0:
        table_values[slot] = values[i]


@wp.kernel
def lookup_keys_kernel(
    keys: wp.array(dtype=wp.uint64),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    indices[i] = hash_lookup(table_keys, table_values, keys[i])


@wp.kernel
def gather_table_keys_kernel(
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    keys_by_index: wp.array(dtype=wp.uint64),
):
    """keys_by_index[table_values[s]] = table_keys[s] for every occupied slot."""
    s = wp.tid()
    v = table_values[s]
    if v >= 0:
        keys_by_index[v] = table_keys[s]
