"""Read-out kernels of the sparse TSDF: observed voxels and zero-crossing surface points.

Both follow count -> scan -> fill: a first kernel writes a per-voxel count, the host scans it and
reads the total once, a second kernel writes each voxel's outputs at its scanned offset, so the
output order is the voxel order (block dense index, then x fastest) on every device.

Surface points follow Open3D's ExtractPointCloud on the field passed in (SparseTSDF passes the
nearest-observation field, see kernels/tsdf.py nearer_observation): a point on every edge from a
voxel to its +x, +y or +z neighbour (looked up across block borders through the hash table)
whose values change sign, at the linear zero crossing. Both voxels must have weight >=
weight_threshold, and the step |phi_a - phi_b| must stay below `max_step`: a sign change between
far-apart values is the edge of an occlusion (a view's ray passing from beside an object into
it) or of the truncation band, not a surface. Normals are the normalised gradient of the same
field (central differences, one-sided where a neighbour is unobserved), interpolated along the
edge like the point.
"""
import warp as wp

from .hashmap import hash_lookup, pack_key

wp.set_module_options({"enable_backward": False})


@wp.func
def split_voxel(i: int, resolution: int) -> wp.vec4i:
    """Flat voxel index -> (block, x, y, z) inside the block (x fastest)."""
    r3 = resolution * resolution * resolution
    b = i / r3
    local = i - b * r3
    return wp.vec4i(b, local % resolution, (local / resolution) % resolution, local / (resolution * resolution))


@wp.func
def unit_step(axis: int) -> wp.vec3i:
    s = wp.vec3i(0, 0, 0)
    s[axis] = 1
    return s


@wp.func
def voxel_centre(bc: wp.vec3i, resolution: int, lx: int, ly: int, lz: int, voxel_size: float) -> wp.vec3:
    return wp.vec3(
        (float(bc[0] * resolution + lx) + 0.5) * voxel_size,
        (float(bc[1] * resolution + ly) + 0.5) * voxel_size,
        (float(bc[2] * resolution + lz) + 0.5) * voxel_size,
    )


@wp.func
def neighbour_index(
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    resolution: int,
    b: int,
    x: int,
    y: int,
    z: int,
) -> int:
    """Flat voxel index of local coordinate (x, y, z) of block b, which may step one voxel out of
    the block on any axis; -1 where that block is not active."""
    bx = int(0)
    by = int(0)
    bz = int(0)
    if x < 0:
        bx = -1
    elif x >= resolution:
        bx = 1
    if y < 0:
        by = -1
    elif y >= resolution:
        by = 1
    if z < 0:
        bz = -1
    elif z >= resolution:
        bz = 1
    nb = b
    if bx != 0 or by != 0 or bz != 0:
        bc = block_coords[b]
        nb = hash_lookup(table_keys, table_values, pack_key(0, bc[0] + bx, bc[1] + by, bc[2] + bz))
        if nb < 0:
            return -1
    lx = x - bx * resolution
    ly = y - by * resolution
    lz = z - bz * resolution
    return nb * resolution * resolution * resolution + (lz * resolution + ly) * resolution + lx


@wp.kernel
def count_observed(weight: wp.array(dtype=wp.float32), min_weight: float, counts: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if weight[i] >= min_weight:
        counts[i] = 1
    else:
        counts[i] = 0


@wp.kernel
def fill_observed(
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    nearest: wp.array(dtype=wp.float32),
    block_coords: wp.array(dtype=wp.vec3i),
    min_weight: float,
    offsets: wp.array(dtype=wp.int32),
    resolution: int,
    voxel_size: float,
    centres: wp.array(dtype=wp.vec3),
    tsdf_out: wp.array(dtype=wp.float32),
    weight_out: wp.array(dtype=wp.float32),
    nearest_out: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    if weight[i] < min_weight:
        return
    v = split_voxel(i, resolution)
    o = offsets[i]
    centres[o] = voxel_centre(block_coords[v[0]], resolution, v[1], v[2], v[3], voxel_size)
    tsdf_out[o] = tsdf[i]
    weight_out[o] = weight[i]
    nearest_out[o] = nearest[i]


@wp.func
def crossing_neighbour(
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    resolution: int,
    v: wp.vec4i,
    axis: int,
    f0: float,
    weight_threshold: float,
    max_step: float,
) -> int:
    """Flat index of the +axis neighbour of voxel v (split_voxel) when the edge to it crosses
    the surface, else -1."""
    d = unit_step(axis)
    n = neighbour_index(table_keys, table_values, block_coords, resolution, v[0], v[1] + d[0], v[2] + d[1], v[3] + d[2])
    if n < 0:
        return -1
    if weight[n] < weight_threshold:
        return -1
    f1 = tsdf[n]
    if f0 * f1 >= 0.0:
        return -1
    if wp.abs(f1 - f0) > max_step:
        return -1
    return n


@wp.func
def gradient(
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    resolution: int,
    weight_threshold: float,
    i: int,
) -> wp.vec3:
    v = split_voxel(i, resolution)
    f = tsdf[i]
    g = wp.vec3(0.0, 0.0, 0.0)
    for axis in range(3):
        d = unit_step(axis)
        ip = neighbour_index(table_keys, table_values, block_coords, resolution, v[0], v[1] + d[0], v[2] + d[1], v[3] + d[2])
        im = neighbour_index(table_keys, table_values, block_coords, resolution, v[0], v[1] - d[0], v[2] - d[1], v[3] - d[2])
        has_p = False
        has_m = False
        if ip >= 0:
            has_p = weight[ip] >= weight_threshold
        if im >= 0:
            has_m = weight[im] >= weight_threshold
        if has_p and has_m:
            g[axis] = 0.5 * (tsdf[ip] - tsdf[im])
        elif has_p:
            g[axis] = tsdf[ip] - f
        elif has_m:
            g[axis] = f - tsdf[im]
    return g


@wp.kernel
def count_crossings(
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    resolution: int,
    weight_threshold: float,
    max_step: float,
    counts: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    counts[i] = 0
    if weight[i] < weight_threshold:
        return
    v = split_voxel(i, resolution)
    f0 = tsdf[i]
    n = int(0)
    for axis in range(3):
        if crossing_neighbour(tsdf, weight, table_keys, table_values, block_coords, resolution, v,
                              axis, f0, weight_threshold, max_step) >= 0:
            n += 1
    counts[i] = n


@wp.kernel
def fill_crossings(
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    resolution: int,
    voxel_size: float,
    weight_threshold: float,
    max_step: float,
    offsets: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if weight[i] < weight_threshold:
        return
    v = split_voxel(i, resolution)
    centre = voxel_centre(block_coords[v[0]], resolution, v[1], v[2], v[3], voxel_size)
    f0 = tsdf[i]
    o = offsets[i]
    g0 = wp.vec3(0.0, 0.0, 0.0)
    have_g0 = False
    for axis in range(3):
        n = crossing_neighbour(tsdf, weight, table_keys, table_values, block_coords, resolution, v,
                               axis, f0, weight_threshold, max_step)
        if n < 0:
            continue
        if not have_g0:
            g0 = gradient(tsdf, weight, table_keys, table_values, block_coords, resolution, weight_threshold, i)
            have_g0 = True
        ratio = f0 / (f0 - tsdf[n])
        p = centre
        p[axis] = p[axis] + ratio * voxel_size
        g1 = gradient(tsdf, weight, table_keys, table_values, block_coords, resolution, weight_threshold, n)
        g = g0 * (1.0 - ratio) + g1 * ratio
        length = wp.length(g)
        if length > 0.0:
            g = g / length
        points[o] = p
        normals[o] = g
        o += 1


@wp.kernel
def join_points_sdf(centres: wp.array(dtype=wp.vec3), tsdf: wp.array(dtype=wp.float32), out: wp.array2d(dtype=wp.float32)):
    i = wp.tid()
    c = centres[i]
    out[i, 0] = c[0]
    out[i, 1] = c[1]
    out[i, 2] = c[2]
    out[i, 3] = tsdf[i]
