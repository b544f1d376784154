"""Grouped uniform-grid nearest-neighbour search, shared by the ICP correspondence search, the
nearest-surface query behind the training targets, and normal estimation.

A `PointGrid` indexes a point set split into groups (one group per model cloud, per ICP
instance or per sample). Each group gets its own dense grid over its bounding box, with a cell
size chosen so that the box holds about `cells_per_point` cells per point of the group; the
cells of all groups live in one array (a group's cells start at `group_cell_offset[g]`) and
the points are stored sorted by cell, so a group's points, and a cell's points, are
contiguous. Dense per-group grids need no hashing: a cell is found by index arithmetic, and
a query outside a group's box skips the cells that do not exist. Points are stored relative to
their group's origin (its bounding-box minimum), which keeps float32 distances accurate for
clouds far from the world origin.

`grid_nearest` finds the nearest point of one group in two phases: shells (rings) of cells of
growing Chebyshev radius around the query's cell until one yields a candidate (or no unvisited
cell can hold a point within the radius), then every cell overlapping the ball of the best
distance so far. A caller that already knows a candidate (the ICP's previous match) starts at
the second phase. Results are exact, and ties in distance go to the smaller original point
index, so the answer does not depend on the order in which points were stored or threads ran.

Build (host side in sdt6d_warp.nearest): group bounds -> group layout -> scan of cell counts
-> one host read of the total -> cell id per point -> stable radix sort -> cell starts.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})

INT_MAX = wp.constant(2147483647)
# The shell bound assumes every point lies inside its cell; floor() in float32 can misplace a
# point on a cell face by a few ulps, so the bound is loosened by this fraction of a cell.
SHELL_SLACK = wp.constant(1.0e-4)


@wp.struct
class PointGrid:
    points: wp.array(dtype=wp.vec3)  # sorted by cell, relative to their group's origin
    point_index: wp.array(dtype=wp.int32)  # original index of each sorted point
    cell_start: wp.array(dtype=wp.int32)  # first sorted point of each cell
    cell_count: wp.array(dtype=wp.int32)
    group_origin: wp.array(dtype=wp.vec3)  # lower corner of the group's grid (= its points' minimum)
    group_extent: wp.array(dtype=wp.vec3)  # its points' maximum minus the origin (for culling)
    group_dims: wp.array(dtype=wp.vec3i)  # cells per axis, (0,0,0) for an empty group
    group_cell_offset: wp.array(dtype=wp.int32)
    group_cell_size: wp.array(dtype=float)


# -- build --------------------------------------------------------------------------------
@wp.kernel
def group_bounds_kernel(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    num_groups: int,
    lower: wp.array2d(dtype=float),
    upper: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int32),
    errors: wp.array(dtype=wp.int32),
):
    """Per-group bounding box and point count; errors[0] counts group ids out of range and
    errors[1] non-finite coordinates."""
    i = wp.tid()
    g = groups[i]
    p = points[i]
    if g < 0 or g >= num_groups:
        wp.atomic_add(errors, 0, 1)
        return
    if not wp.isfinite(p):
        wp.atomic_add(errors, 1, 1)
        return
    wp.atomic_add(counts, g, 1)
    for a in range(3):
        wp.atomic_min(lower, g, a, p[a])
        wp.atomic_max(upper, g, a, p[a])


@wp.func
def dims_for(extent: wp.vec3, h: float) -> wp.vec3i:
    # floor(e/h) + 1 cells cover [0, e] including a point exactly on the upper face
    return wp.vec3i(int(wp.floor(extent[0] / h)) + 1, int(wp.floor(extent[1] / h)) + 1, int(wp.floor(extent[2] / h)) + 1)


@wp.kernel
def group_layout_kernel(
    lower: wp.array2d(dtype=float),
    upper: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int32),
    cells_per_point: float,
    min_cell_size: float,
    group_origin: wp.array(dtype=wp.vec3),
    group_extent: wp.array(dtype=wp.vec3),
    group_dims: wp.array(dtype=wp.vec3i),
    group_cell_size: wp.array(dtype=float),
    group_cells: wp.array(dtype=wp.int32),
):
    """Smallest cell size (found by bisection) whose grid over the group's box has at most
    cells_per_point * count cells, but never below min_cell_size."""
    g = wp.tid()
    n = counts[g]
    if n == 0:
        group_origin[g] = wp.vec3(0.0)
        group_extent[g] = wp.vec3(0.0)
        group_dims[g] = wp.vec3i(0, 0, 0)
        group_cell_size[g] = 1.0
        group_cells[g] = 0
        return
    lo = wp.vec3(lower[g, 0], lower[g, 1], lower[g, 2])
    hi = wp.vec3(upper[g, 0], upper[g, 1], upper[g, 2])
    extent = hi - lo
    target = wp.max(1, int(cells_per_point * float(n)))
    longest = wp.max(extent[0], wp.max(extent[1], extent[2]))
    h = wp.max(min_cell_size, 1.0e-9)
    if longest > 0.0:
        h_big = longest * 1.001  # one cell per axis: always within target
        h_small = longest / (2.0 * float(target) + 2.0)  # the longest axis alone exceeds target
        for _it in range(40):
            mid = 0.5 * (h_small + h_big)
            d = dims_for(extent, mid)
            # float product: tiny trial sizes would overflow int32
            if float(d[0]) * float(d[1]) * float(d[2]) <= float(target):
                h_big = mid
            else:
                h_small = mid
        h = wp.max(h_big, min_cell_size)
    dims = dims_for(extent, h)
    group_origin[g] = lo
    group_extent[g] = extent
    group_dims[g] = dims
    group_cell_size[g] = h
    group_cells[g] = dims[0] * dims[1] * dims[2]


@wp.func
def cell_coord(q: wp.vec3, origin: wp.vec3, h: float) -> wp.vec3i:
    """Unclamped integer cell of q (kept inside +-2^30 so far-away queries cannot overflow)."""
    r = (q - origin) / h
    lim = 1.0e9
    return wp.vec3i(
        int(wp.floor(wp.clamp(r[0], -lim, lim))),
        int(wp.floor(wp.clamp(r[1], -lim, lim))),
        int(wp.floor(wp.clamp(r[2], -lim, lim))),
    )


@wp.kernel
def point_cells_kernel(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    group_origin: wp.array(dtype=wp.vec3),
    group_dims: wp.array(dtype=wp.vec3i),
    group_cell_offset: wp.array(dtype=wp.int32),
    group_cell_size: wp.array(dtype=float),
    cell_of_point: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    cell_count: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    g = groups[i]
    d = group_dims[g]
    c = cell_coord(points[i], group_origin[g], group_cell_size[g])
    cx = wp.clamp(c[0], 0, d[0] - 1)
    cy = wp.clamp(c[1], 0, d[1] - 1)
    cz = wp.clamp(c[2], 0, d[2] - 1)
    cell = group_cell_offset[g] + (cx * d[1] + cy) * d[2] + cz
    cell_of_point[i] = cell
    order[i] = i
    wp.atomic_add(cell_count, cell, 1)


@wp.kernel
def gather_sorted_kernel(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    group_origin: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=wp.vec3),
    point_index: wp.array(dtype=wp.int32),
):
    # stored relative to the group's origin: distances between small numbers keep float32
    # precision for clouds far from the world origin (p - origin is exact for p near origin)
    j = wp.tid()
    i = order[j]
    sorted_points[j] = points[i] - group_origin[groups[i]]
    point_index[j] = i


@wp.kernel
def gather_points_kernel(points: wp.array(dtype=wp.vec3), index: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3)):
    j = wp.tid()
    out[j] = points[index[j]]


@wp.kernel
def local_points_kernel(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    group_origin: wp.array(dtype=wp.vec3),
    local_points: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    local_points[i] = points[i] - group_origin[groups[i]]


# -- queries ------------------------------------------------------------------------------
@wp.func
def box_distance_sq(q: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> float:
    dx = wp.max(0.0, wp.max(lo[0] - q[0], q[0] - hi[0]))
    dy = wp.max(0.0, wp.max(lo[1] - q[1], q[1] - hi[1]))
    dz = wp.max(0.0, wp.max(lo[2] - q[2], q[2] - hi[2]))
    return dx * dx + dy * dy + dz * dz


@wp.func
def axis_gap_sq(v: float, cell_lo: float, h: float, margin: float) -> float:
    """Squared gap along one axis between v and the cell [cell_lo, cell_lo + h], the cell
    grown by `margin` (floor() in float32 may file a point a few ulps outside its cell, and
    pruning must never skip it)."""
    gap = wp.max(0.0, wp.max(cell_lo - margin - v, v - (cell_lo + h + margin)))
    return gap * gap


@wp.func
def scan_cells(
    grid: PointGrid,
    g_off: int,
    dims: wp.vec3i,
    origin: wp.vec3,
    h: float,
    q: wp.vec3,
    lo: wp.vec3i,
    hi: wp.vec3i,
    shell: int,
    centre: wp.vec3i,
    d2_in: float,
    idx_in: int,
):
    """Scan the cells of the block lo..hi (already clipped to the grid) whose box lies within
    sqrt(d2) of q; with shell >= 0 only the cells at Chebyshev distance `shell` from `centre`.
    Candidates must beat (d2, idx) in the order (distance^2, original index)."""
    margin = SHELL_SLACK * h
    d2 = d2_in
    idx = idx_in
    for x in range(lo[0], hi[0] + 1):
        gx = axis_gap_sq(q[0], origin[0] + float(x) * h, h, margin)
        if gx <= d2:
            for y in range(lo[1], hi[1] + 1):
                gxy = gx + axis_gap_sq(q[1], origin[1] + float(y) * h, h, margin)
                if gxy <= d2:
                    z_step = 1
                    z_lo = lo[2]
                    z_hi = hi[2]
                    if shell > 0 and wp.abs(x - centre[0]) != shell and wp.abs(y - centre[1]) != shell:
                        # inside the shell's x and y faces only its two z caps belong to it
                        z_lo = centre[2] - shell
                        z_hi = centre[2] + shell
                        z_step = 2 * shell
                    for z in range(z_lo, z_hi + 1, z_step):
                        if z >= lo[2] and z <= hi[2]:
                            if gxy + axis_gap_sq(q[2], origin[2] + float(z) * h, h, margin) <= d2:
                                cell = g_off + (x * dims[1] + y) * dims[2] + z
                                start = grid.cell_start[cell]
                                for j in range(start, start + grid.cell_count[cell]):
                                    e = grid.points[j] - q
                                    dj = wp.dot(e, e)
                                    if dj <= d2:
                                        kj = grid.point_index[j]
                                        if dj < d2 or kj < idx:
                                            d2 = dj
                                            idx = kj
    return d2, idx


@wp.func
def grid_nearest(grid: PointGrid, g: int, q: wp.vec3, best_d2: float, best_idx: int):
    """grid_nearest_local for a query in the grid's frame."""
    return grid_nearest_local(grid, g, q - grid.group_origin[g], best_d2, best_idx)


@wp.func
def grid_nearest_local(grid: PointGrid, g: int, q: wp.vec3, best_d2: float, best_idx: int):
    """Nearest point of group g to q that beats (best_d2, best_idx) in the order
    (distance^2, original index). Start from (max_distance^2, INT_MAX) to accept points at
    exactly max_distance, or from (d2, -1) to accept only strictly closer points.
    Returns the (possibly unchanged) pair; the index is the point's original index.
    q is relative to the group's origin (grid.group_origin[g]), like the stored points.

    Phase 1 visits shells of cells around q's cell until one yields a candidate (skipped when
    the radius is already within a cell edge); phase 2 then scans every cell that overlaps
    the ball of the best distance so far, which makes the answer exact."""
    dims = grid.group_dims[g]
    if dims[0] == 0:
        return best_d2, best_idx
    origin = wp.vec3(0.0)
    if box_distance_sq(q, origin, grid.group_extent[g]) > best_d2:
        return best_d2, best_idx
    h = grid.group_cell_size[g]
    g_off = grid.group_cell_offset[g]
    top = dims - wp.vec3i(1, 1, 1)
    d2 = best_d2
    idx = best_idx
    if d2 > h * h:
        c = cell_coord(q, origin, h)
        r = (q - origin) / h
        # distance from q to the nearest face of its own cell: points k shells out are at
        # least (k - 1) * h + face away
        face = wp.min(
            wp.min(wp.min(r[0] - float(c[0]), float(c[0] + 1) - r[0]), wp.min(r[1] - float(c[1]), float(c[1] + 1) - r[1])),
            wp.min(r[2] - float(c[2]), float(c[2] + 1) - r[2]),
        )
        face = (wp.max(face, 0.0) - SHELL_SLACK) * h
        # the first shell that touches the grid
        k = wp.max(
            wp.max(wp.max(0, -c[0]), c[0] - top[0]),
            wp.max(wp.max(wp.max(0, -c[1]), c[1] - top[1]), wp.max(wp.max(0, -c[2]), c[2] - top[2])),
        )
        while idx == best_idx:
            if k > 0:
                bound = float(k - 1) * h + face
                if bound > 0.0 and bound * bound > d2:
                    return d2, idx  # nothing within the radius
            lo = wp.vec3i(wp.max(c[0] - k, 0), wp.max(c[1] - k, 0), wp.max(c[2] - k, 0))
            hi = wp.vec3i(wp.min(c[0] + k, top[0]), wp.min(c[1] + k, top[1]), wp.min(c[2] + k, top[2]))
            d2, idx = scan_cells(grid, g_off, dims, origin, h, q, lo, hi, k, c, d2, idx)
            if c[0] - k <= 0 and c[1] - k <= 0 and c[2] - k <= 0:
                if c[0] + k >= top[0] and c[1] + k >= top[1] and c[2] + k >= top[2]:
                    return d2, idx  # the shells have covered the whole grid
            k += 1
    # every point closer than the best so far lies in the box q +- sqrt(d2)
    rad = wp.sqrt(d2) + SHELL_SLACK * h
    lo = cell_coord(q - wp.vec3(rad), origin, h)
    hi = cell_coord(q + wp.vec3(rad), origin, h)
    lo = wp.vec3i(wp.max(lo[0], 0), wp.max(lo[1], 0), wp.max(lo[2], 0))
    hi = wp.vec3i(wp.min(hi[0], top[0]), wp.min(hi[1], top[1]), wp.min(hi[2], top[2]))
    d2, idx = scan_cells(grid, g_off, dims, origin, h, q, lo, hi, -1, lo, d2, idx)
    return d2, idx


@wp.kernel
def nearest_in_group_kernel(
    grid: PointGrid,
    queries: wp.array(dtype=wp.vec3),
    query_group: wp.array(dtype=wp.int32),
    max_d2: float,
    nearest_index: wp.array(dtype=wp.int32),
    nearest_d2: wp.array(dtype=float),
):
    """Plain grouped query: nearest point of group query_group[i] within sqrt(max_d2)."""
    i = wp.tid()
    d2, idx = grid_nearest(grid, query_group[i], queries[i], max_d2, INT_MAX)
    if idx == INT_MAX:
        nearest_index[i] = -1
        nearest_d2[i] = wp.inf
    else:
        nearest_index[i] = idx
        nearest_d2[i] = d2


@wp.kernel
def nearest_posed_kernel(
    grid: PointGrid,
    queries: wp.array(dtype=wp.vec3),
    query_sample: wp.array(dtype=wp.int32),
    sample_instance_start: wp.array(dtype=wp.int32),
    sample_instances: wp.array(dtype=wp.int32),
    instance_model: wp.array(dtype=wp.int32),
    instance_rotation: wp.array(dtype=wp.mat33),
    instance_translation: wp.array(dtype=wp.vec3),
    max_d2: float,
    point_index: wp.array(dtype=wp.int32),
    instance: wp.array(dtype=wp.int32),
    distance: wp.array(dtype=float),
):
    """Nearest point over the posed model clouds of the query's sample. Each instance's model
    is searched in the model frame (query mapped by the inverse pose), with the best distance
    so far as the radius; ties go to the smaller instance, then the smaller point index."""
    i = wp.tid()
    s = query_sample[i]
    q = queries[i]
    best_d2 = max_d2
    best_b = INT_MAX
    best_idx = INT_MAX
    for j in range(sample_instance_start[s], sample_instance_start[s + 1]):
        b = sample_instances[j]
        q_model = wp.transpose(instance_rotation[b]) * (q - instance_translation[b])
        # an earlier (smaller) instance keeps a tie, a later one must be strictly closer
        start_idx = INT_MAX
        if best_b < b:
            start_idx = -1
        d2, idx = grid_nearest(grid, instance_model[b], q_model, best_d2, start_idx)
        if idx != start_idx:
            best_d2 = d2
            best_idx = idx
            best_b = b
    if best_b == INT_MAX:
        point_index[i] = -1
        instance[i] = -1
        distance[i] = wp.inf
    else:
        point_index[i] = best_idx
        instance[i] = best_b
        distance[i] = wp.sqrt(best_d2)


@wp.kernel
def estimate_normals_kernel(
    grid: PointGrid,
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    radius_scale: float,
    fixed_radius: float,
    normals: wp.array(dtype=wp.vec3),
):
    """PCA normal of every point from the points of its group within the radius (fixed_radius
    if > 0, else radius_scale cell sizes of the group): the eigenvector of the neighbourhood
    covariance with the smallest eigenvalue. Fewer than 3 neighbours give a zero normal, which
    makes the point inert in point-to-plane ICP. The sign is arbitrary (the point-to-plane
    residual is squared, so it does not matter there)."""
    i = wp.tid()
    g = groups[i]
    p = points[i]
    dims = grid.group_dims[g]
    h = grid.group_cell_size[g]
    rad = fixed_radius
    if rad <= 0.0:
        rad = radius_scale * h
    r2 = rad * rad
    p = p - grid.group_origin[g]  # the stored points' frame
    origin = wp.vec3(0.0)
    g_off = grid.group_cell_offset[g]
    lo = cell_coord(p - wp.vec3(rad), origin, h)
    hi = cell_coord(p + wp.vec3(rad), origin, h)
    n = int(0)
    s = wp.vec3(0.0)
    ss = wp.mat33(0.0)
    for x in range(wp.max(lo[0], 0), wp.min(hi[0], dims[0] - 1) + 1):
        for y in range(wp.max(lo[1], 0), wp.min(hi[1], dims[1] - 1) + 1):
            for z in range(wp.max(lo[2], 0), wp.min(hi[2], dims[2] - 1) + 1):
                cell = g_off + (x * dims[1] + y) * dims[2] + z
                start = grid.cell_start[cell]
                for j in range(start, start + grid.cell_count[cell]):
                    d = grid.points[j] - p  # relative to p: no cancellation far from the origin
                    if wp.dot(d, d) <= r2:
                        n += 1
                        s += d
                        ss += wp.outer(d, d)
    if n < 3:
        normals[i] = wp.vec3(0.0)
        return
    mean = s / float(n)
    cov = ss / float(n) - wp.outer(mean, mean)
    Q = wp.mat33()
    ev = wp.vec3()
    wp.eig3(cov, Q, ev)
    k = int(0)
    if ev[1] < ev[k]:
        k = 1
    if ev[2] < ev[k]:
        k = 2
    nrm = wp.vec3(Q[0, k], Q[1, k], Q[2, k])
    ln = wp.length(nrm)
    if ln > 0.0:
        normals[i] = nrm / ln
    else:
        normals[i] = wp.vec3(0.0)


# -- small helpers for the host wrappers ----------------------------------------------------
@wp.kernel
def int_range_kernel(values: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    """out[0] = min, out[1] = max (initialise to INT_MAX, -INT_MAX)."""
    i = wp.tid()
    wp.atomic_min(out, 0, values[i])
    wp.atomic_max(out, 1, values[i])


@wp.kernel
def count_non_finite_kernel(points: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
    """out[0] += 1 for every point with a NaN or infinite coordinate."""
    i = wp.tid()
    if not wp.isfinite(points[i]):
        wp.atomic_add(out, 0, 1)


@wp.kernel
def scan_total_kernel(counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32), slot: int):
    """out[slot] = total of an exclusive scan (last offset + last count)."""
    n = counts.shape[0]
    out[slot] = offsets[n - 1] + counts[n - 1]


@wp.kernel
def sqrt_kernel(values: wp.array(dtype=float)):
    i = wp.tid()
    values[i] = wp.sqrt(values[i])
