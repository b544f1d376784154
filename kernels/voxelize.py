"""Point -> voxel site kernel of the voxelizer (sdt6d_warp.sparse.ops.voxelize).

Each point p of batch b gets the site v = floor((p - origin[b]) / voxel_size), computed in float64
with a true floor (world coordinates may be negative; truncation toward zero would fold the voxels
either side of the origin into one). The wrapper then keys and groups the sites with
kernels/sparse_ops.py, once the largest site per axis (the grid's extent) is known.

Bad points are counted instead of placed, and the host wrapper raises with the counts:
stats[0] non-finite points, stats[1] points below the origin, stats[2] sites past the packable
range, stats[3] batch ids outside [0, batch_count); stats[4:7] the largest site per axis.
"""
import warp as wp

from .hashmap import COORD_OFFSET

wp.set_module_options({"enable_backward": False})


@wp.kernel
def point_sites_kernel(
    points: wp.array(dtype=wp.vec3d),
    batch: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    voxel_size: wp.float64,
    batch_count: int,
    sites: wp.array2d(dtype=wp.int32),
    stats: wp.array(dtype=wp.int32),
):
    """sites[i] = [batch, x, y, z] of point i ([0, 0, 0, 0] for a counted bad point)."""
    i = wp.tid()
    sites[i, 0] = 0
    sites[i, 1] = 0
    sites[i, 2] = 0
    sites[i, 3] = 0
    b = batch[i]
    if b < 0 or b >= batch_count:
        wp.atomic_add(stats, 3, 1)
        return
    p = points[i]
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        wp.atomic_add(stats, 0, 1)
        return
    o = origin[b]
    fx = wp.floor((p[0] - o[0]) / voxel_size)
    fy = wp.floor((p[1] - o[1]) / voxel_size)
    fz = wp.floor((p[2] - o[2]) / voxel_size)
    if fx < wp.float64(0.0) or fy < wp.float64(0.0) or fz < wp.float64(0.0):
        wp.atomic_add(stats, 1, 1)
        return
    limit = wp.float64(COORD_OFFSET - 1)
    if fx > limit or fy > limit or fz > limit:
        wp.atomic_add(stats, 2, 1)
        return
    x = int(fx)
    y = int(fy)
    z = int(fz)
    wp.atomic_max(stats, 4, x)
    wp.atomic_max(stats, 5, y)
    wp.atomic_max(stats, 6, z)
    sites[i, 0] = b
    sites[i, 1] = x
    sites[i, 2] = y
    sites[i, 3] = z
