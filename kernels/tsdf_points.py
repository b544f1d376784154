"""Back-projection of packed depth images to world points, and voxel down-sampling of points.

The depth buffer is the one kernels/tsdf.py packs (metric float32, 0 = invalid, views
concatenated). Back-projection is count -> scan -> fill, so points keep pixel order (view, row,
column) on every device. Down-sampling keys each point's voxel in the shared hash table and
averages the points of each voxel (float atomics: on CUDA the last bits of a mean depend on the
order of the additions).
"""
import warp as wp

from .hashmap import EMPTY_KEY, coords_in_range, pack_key
from .pixel_views import view_of_pixel

wp.set_module_options({"enable_backward": False})


@wp.kernel
def count_valid(depth: wp.array(dtype=wp.float32), counts: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if depth[i] > 0.0:
        counts[i] = 1
    else:
        counts[i] = 0


@wp.kernel
def fill_points(
    depth: wp.array(dtype=wp.float32),
    pixel_offsets: wp.array(dtype=wp.int32),
    widths: wp.array(dtype=wp.int32),
    K_inv: wp.array(dtype=wp.mat33),
    R_c2w: wp.array(dtype=wp.mat33),
    cam_centre: wp.array(dtype=wp.vec3),
    num_views: int,
    offsets: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    d = depth[i]
    if d <= 0.0:
        return
    c = view_of_pixel(pixel_offsets, num_views, i)
    local = i - pixel_offsets[c]
    w = widths[c]
    u = float(local % w)
    v = float(local / w)
    ray = R_c2w[c] * (K_inv[c] * wp.vec3(u, v, 1.0))
    points[offsets[i]] = cam_centre[c] + ray * d


@wp.kernel
def voxel_keys(
    points: wp.array(dtype=wp.vec3),
    voxel_size: float,
    keys: wp.array(dtype=wp.uint64),
    range_errors: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    p = points[i]
    x = int(wp.floor(p[0] / voxel_size))
    y = int(wp.floor(p[1] / voxel_size))
    z = int(wp.floor(p[2] / voxel_size))
    if coords_in_range(0, x, y, z):
        keys[i] = pack_key(0, x, y, z)
    else:
        keys[i] = EMPTY_KEY
        wp.atomic_add(range_errors, 0, 1)


@wp.kernel
def accumulate_voxels(
    points: wp.array(dtype=wp.vec3),
    index: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    j = index[i]
    wp.atomic_add(sums, j, points[i])
    wp.atomic_add(counts, j, 1)


@wp.kernel
def mean_voxels(sums: wp.array(dtype=wp.vec3), counts: wp.array(dtype=wp.int32), means: wp.array(dtype=wp.vec3)):
    j = wp.tid()
    means[j] = sums[j] / float(counts[j])
