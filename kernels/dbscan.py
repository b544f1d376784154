"""DBSCAN kernels (sdt6d_warp.cluster drives them): grid cells of edge eps / sqrt(3), core
points, connected components of core cells by a lock-free union-find, border points, labels.

Cells: points get the 64-bit key (batch, cell x, y, z) of kernels/hashmap.py, a stable radix sort
groups them by cell, and the voxel hash table maps a cell key to its dense cell id. A cell's
diagonal is at most eps, so
  * every point of a cell with >= min_samples points is core without any distance test,
  * all core points of one cell belong to the same cluster, so the union-find runs over cells,
  * neighbours within eps are at most 2 cells away along each axis (3 cells are > 1.15 eps).
Batches have different keys, so points of different samples never meet.

Union-find (CUDA-safe): parent[c] only ever points to a smaller cell id; a root is hooked
under another by atomic CAS on parent[root] (larger root under smaller), and a failed CAS
continues from the value it returned, so every retry makes progress. Finds halve paths with
plain stores, which is safe because they only ever write an ancestor.

Labels: cluster k is the one whose smallest core point index is the k-th smallest, which is the
order in which scikit-learn's DBSCAN numbers its clusters. A border point (non-core with a core
point within eps) joins the cluster of its nearest core neighbour (ties: smaller index).
"""
import warp as wp

from .hashmap import EMPTY_KEY, coords_in_range, hash_lookup, pack_key, unpack_key

wp.set_module_options({"enable_backward": False})


@wp.kernel
def lower_bound_kernel(points: wp.array(dtype=wp.vec3), lower: wp.array(dtype=float), errors: wp.array(dtype=wp.int32)):
    i = wp.tid()
    p = points[i]
    if not wp.isfinite(p):
        wp.atomic_add(errors, 1, 1)
        return
    for a in range(3):
        wp.atomic_min(lower, a, p[a])


@wp.kernel
def cell_keys_kernel(
    points: wp.array(dtype=wp.vec3),
    batch: wp.array(dtype=wp.int32),
    has_batch: int,
    lower: wp.array(dtype=float),
    inv_side: float,
    keys: wp.array(dtype=wp.uint64),
    order: wp.array(dtype=wp.int32),
    errors: wp.array(dtype=wp.int32),
):
    """errors[0]: points whose cell or batch falls outside the packable key range."""
    i = wp.tid()
    p = points[i]
    b = int(0)
    if has_batch != 0:
        b = batch[i]
    order[i] = i
    lo = wp.vec3(lower[0], lower[1], lower[2])
    r = (p - lo) * inv_side
    lim = 1.0e9
    x = int(wp.floor(wp.clamp(r[0], -lim, lim)))
    y = int(wp.floor(wp.clamp(r[1], -lim, lim)))
    z = int(wp.floor(wp.clamp(r[2], -lim, lim)))
    # the neighbour search looks 2 cells further out, which must still pack
    if coords_in_range(b, x - 2, y - 2, z - 2) and coords_in_range(b, x + 2, y + 2, z + 2):
        keys[i] = pack_key(b, x, y, z)
    else:
        keys[i] = EMPTY_KEY
        wp.atomic_add(errors, 0, 1)


@wp.kernel
def cell_heads_kernel(sorted_keys: wp.array(dtype=wp.uint64), heads: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i == 0 or sorted_keys[i] != sorted_keys[i - 1]:
        heads[i] = 1
    else:
        heads[i] = 0


@wp.kernel
def cell_fill_kernel(
    points: wp.array(dtype=wp.vec3),
    sorted_keys: wp.array(dtype=wp.uint64),
    order: wp.array(dtype=wp.int32),
    cell_scan: wp.array(dtype=wp.int32),
    batch: wp.array(dtype=wp.int32),
    has_batch: int,
    sorted_points: wp.array(dtype=wp.vec3),
    sorted_batch: wp.array(dtype=wp.int32),
    cell_of: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    cell_keys: wp.array(dtype=wp.uint64),
):
    """cell_start has num_cells + 1 entries; the last is set by the host wrapper."""
    i = wp.tid()
    c = cell_scan[i] - 1
    src = order[i]
    sorted_points[i] = points[src]
    b = int(0)
    if has_batch != 0:
        b = batch[src]
    sorted_batch[i] = b
    cell_of[i] = c
    if i == 0 or sorted_keys[i] != sorted_keys[i - 1]:
        cell_start[c] = i
        cell_keys[c] = sorted_keys[i]


@wp.struct
class CellGrid:
    """Points sorted by cell, the cells, and the geometry every DBSCAN kernel shares."""
    sorted_points: wp.array(dtype=wp.vec3)
    sorted_batch: wp.array(dtype=wp.int32)
    order: wp.array(dtype=wp.int32)  # input index of each sorted point
    cell_of: wp.array(dtype=wp.int32)  # cell of each sorted point
    cell_start: wp.array(dtype=wp.int32)  # num_cells + 1 entries
    cell_keys: wp.array(dtype=wp.uint64)
    table_keys: wp.array(dtype=wp.uint64)  # cell key -> cell id (kernels/hashmap.py)
    table_values: wp.array(dtype=wp.int32)
    lower: wp.vec3
    inv_side: float
    side: float
    eps2: float


@wp.func
def cell_box_distance_sq(grid: CellGrid, p: wp.vec3, x: int, y: int, z: int) -> float:
    """Squared distance from p to cell (x, y, z), the cell grown by 1e-4 of its edge: floor()
    in float32 may file a point a few ulps outside its cell, and pruning must never skip it."""
    side = grid.side
    margin = 1.0e-4 * side
    bl = grid.lower + wp.vec3(float(x), float(y), float(z)) * side - wp.vec3(margin)
    bh = bl + wp.vec3(side + 2.0 * margin)
    dx = wp.max(0.0, wp.max(bl[0] - p[0], p[0] - bh[0]))
    dy = wp.max(0.0, wp.max(bl[1] - p[1], p[1] - bh[1]))
    dz = wp.max(0.0, wp.max(bl[2] - p[2], p[2] - bh[2]))
    return dx * dx + dy * dy + dz * dz


@wp.func
def own_cell(grid: CellGrid, p: wp.vec3) -> wp.vec3i:
    """The same float operations as cell_keys_kernel, so a point finds its own key."""
    r = (p - grid.lower) * grid.inv_side
    return wp.vec3i(int(wp.floor(r[0])), int(wp.floor(r[1])), int(wp.floor(r[2])))


@wp.func
def neighbour_cell(grid: CellGrid, p: wp.vec3, b: int, c: wp.vec3i, offset: int, radius2: float) -> int:
    """Cell id of the neighbour `offset` (0..124 over (dx, dy, dz) in -2..2) of cell c in
    batch b, or -1 when it is empty or farther than sqrt(radius2) from p."""
    x = c[0] + offset / 25 - 2
    y = c[1] + (offset / 5) % 5 - 2
    z = c[2] + offset % 5 - 2
    if cell_box_distance_sq(grid, p, x, y, z) > radius2:
        return -1
    return hash_lookup(grid.table_keys, grid.table_values, pack_key(b, x, y, z))


@wp.kernel
def core_kernel(grid: CellGrid, min_samples: int, core: wp.array(dtype=wp.int32)):
    """core[i] = 1 when at least min_samples points (itself included) lie within eps."""
    i = wp.tid()
    c = grid.cell_of[i]
    own = grid.cell_start[c + 1] - grid.cell_start[c]
    if own >= min_samples:
        core[i] = 1
        return
    p = grid.sorted_points[i]
    b = grid.sorted_batch[i]
    cc = own_cell(grid, p)
    count = own  # the own cell's points are all within eps
    for offset in range(125):
        if offset != 62 and count < min_samples:  # 62 is (0, 0, 0)
            nc = neighbour_cell(grid, p, b, cc, offset, grid.eps2)
            if nc >= 0:
                for j in range(grid.cell_start[nc], grid.cell_start[nc + 1]):
                    d = grid.sorted_points[j] - p
                    if wp.dot(d, d) <= grid.eps2:
                        count += 1
    if count >= min_samples:
        core[i] = 1
    else:
        core[i] = 0


@wp.kernel
def cell_core_kernel(core: wp.array(dtype=wp.int32), cell_of: wp.array(dtype=wp.int32), cell_has_core: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if core[i] != 0:
        cell_has_core[cell_of[i]] = 1  # every writer stores the same value


@wp.kernel
def init_parent_kernel(parent: wp.array(dtype=wp.int32)):
    c = wp.tid()
    parent[c] = c


@wp.func
def find_root(parent: wp.array(dtype=wp.int32), x: int) -> int:
    node = x
    while True:
        p = parent[node]
        if p == node:
            return node
        gp = parent[p]
        if gp != p:
            parent[node] = gp  # path halving; gp is an ancestor, so this race is benign
        node = p
    return node


@wp.func
def union_cells(parent: wp.array(dtype=wp.int32), a: int, b: int):
    ra = find_root(parent, a)
    rb = find_root(parent, b)
    while ra != rb:
        hi = wp.max(ra, rb)
        lo = wp.min(ra, rb)
        old = wp.atomic_cas(parent, hi, hi, lo)
        if old == hi:
            return
        # hi was hooked elsewhere meanwhile: carry on from where it now points
        ra = find_root(parent, old)
        rb = find_root(parent, lo)


@wp.kernel
def union_kernel(
    grid: CellGrid,
    core: wp.array(dtype=wp.int32),
    cell_has_core: wp.array(dtype=wp.int32),
    parent: wp.array(dtype=wp.int32),
):
    """One thread per (cell, neighbour offset): links the two cells when some core point of
    one lies within eps of some core point of the other. Each unordered pair is tested once
    (from the smaller cell id), and not at all once both are known to share a component."""
    tid = wp.tid()
    a = tid / 125
    offset = tid - a * 125
    if offset == 62:  # (0, 0, 0)
        return
    if cell_has_core[a] == 0:
        return
    ca = unpack_key(grid.cell_keys[a])
    x = ca[1] + offset / 25 - 2
    y = ca[2] + (offset / 5) % 5 - 2
    z = ca[3] + offset % 5 - 2
    nc = hash_lookup(grid.table_keys, grid.table_values, pack_key(ca[0], x, y, z))
    if nc <= a:
        return
    if cell_has_core[nc] == 0:
        return
    if find_root(parent, a) == find_root(parent, nc):
        return
    for i in range(grid.cell_start[a], grid.cell_start[a + 1]):
        if core[i] != 0:
            p = grid.sorted_points[i]
            if cell_box_distance_sq(grid, p, x, y, z) <= grid.eps2:
                for j in range(grid.cell_start[nc], grid.cell_start[nc + 1]):
                    if core[j] != 0:
                        d = grid.sorted_points[j] - p
                        if wp.dot(d, d) <= grid.eps2:
                            union_cells(parent, a, nc)
                            return


@wp.kernel
def flatten_kernel(parent: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    c = wp.tid()
    root[c] = find_root(parent, c)


@wp.kernel
def border_kernel(
    grid: CellGrid,
    core: wp.array(dtype=wp.int32),
    cell_has_core: wp.array(dtype=wp.int32),
    root: wp.array(dtype=wp.int32),
    point_root: wp.array(dtype=wp.int32),
):
    """Component root of every point: its own cell's for core points, the nearest core
    neighbour's (ties: smaller input index) for border points, -1 for noise."""
    i = wp.tid()
    if core[i] != 0:
        point_root[i] = root[grid.cell_of[i]]
        return
    p = grid.sorted_points[i]
    b = grid.sorted_batch[i]
    cc = own_cell(grid, p)
    best_d2 = grid.eps2
    best_idx = int(2147483647)
    best_cell = int(-1)
    for offset in range(125):
        nc = neighbour_cell(grid, p, b, cc, offset, best_d2)
        if nc >= 0:
            if cell_has_core[nc] != 0:
                for j in range(grid.cell_start[nc], grid.cell_start[nc + 1]):
                    if core[j] != 0:
                        d = grid.sorted_points[j] - p
                        d2 = wp.dot(d, d)
                        if d2 <= best_d2:
                            k = grid.order[j]
                            if d2 < best_d2 or k < best_idx:
                                best_d2 = d2
                                best_idx = k
                                best_cell = nc
    if best_cell >= 0:
        point_root[i] = root[best_cell]
    else:
        point_root[i] = -1


@wp.kernel
def root_min_kernel(
    order: wp.array(dtype=wp.int32),
    core: wp.array(dtype=wp.int32),
    point_root: wp.array(dtype=wp.int32),
    root_min: wp.array(dtype=wp.int32),
):
    """Smallest input index of a core point per component (root_min starts at INT_MAX)."""
    i = wp.tid()
    if core[i] != 0:
        wp.atomic_min(root_min, point_root[i], order[i])


@wp.kernel
def cluster_heads_kernel(
    order: wp.array(dtype=wp.int32),
    core: wp.array(dtype=wp.int32),
    point_root: wp.array(dtype=wp.int32),
    root_min: wp.array(dtype=wp.int32),
    heads: wp.array(dtype=wp.int32),
):
    """heads[input index] = 1 for the smallest core point of each cluster (heads starts at 0)."""
    i = wp.tid()
    if core[i] != 0:
        k = order[i]
        if root_min[point_root[i]] == k:
            heads[k] = 1


@wp.kernel
def labels_kernel(
    order: wp.array(dtype=wp.int32),
    point_root: wp.array(dtype=wp.int32),
    root_min: wp.array(dtype=wp.int32),
    head_scan: wp.array(dtype=wp.int32),
    labels: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    r = point_root[i]
    if r < 0:
        labels[order[i]] = -1
    else:
        labels[order[i]] = head_scan[root_min[r]] - 1
