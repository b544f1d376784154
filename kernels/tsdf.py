"""Sparse TSDF fusion kernels: depth packing, block activation and voxel integration.

Every view of a call lives in one flat float32 buffer of metric depth (view c owns pixels
[pixel_offsets[c], pixel_offsets[c] + W_c * H_c), row-major), so one launch covers all views
whatever their sizes and intrinsics. Invalid pixels (0, NaN, inf, outside [depth_min,
depth_max], masked out) are stored as 0 by the packing kernel, so the later kernels test d > 0
only.

Block activation inserts block keys into the shared hash table (kernels/hashmap.py) and stamps
the slot of every block the call touches; `gather_blocks` then copies each resident block's
coordinates and stamp into dense arrays indexed by the block's dense index. The integration
kernel runs one thread per voxel of the active blocks and loops over the views in registers,
writing each voxel once: Open3D's averaged TSDF and weight, and the nearest observation that
surface extraction reads (nearer_observation).

Conventions: voxel g (integer, world grid) has its centre at (g + 0.5) * voxel_size; block b holds
voxels b * L .. b * L + L - 1 per axis, x fastest inside a block (Open3D's layout); a camera point
projects to the nearest pixel, pixel centres at integer coordinates (OpenCV / BOP).
"""
from typing import Any

import warp as wp

from .hashmap import EMPTY_KEY, coords_in_range, hash_find, hash_insert, pack_key, unpack_key
from .pixel_views import view_of_pixel

wp.set_module_options({"enable_backward": False})


@wp.func
def metric_depth(raw: float, depth_scale: float, depth_min: float, depth_max: float) -> float:
    """raw / depth_scale, or 0 where invalid. NaN fails every comparison and depth_max is
    finite, so NaN and inf are rejected too."""
    d = raw / depth_scale
    if d > 0.0 and d >= depth_min and d <= depth_max:
        return d
    return 0.0


@wp.kernel
def pack_depth(
    src: wp.array(dtype=Any),
    depth_scale: float,
    depth_min: float,
    depth_max: float,
    dst_offset: int,
    dst: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    dst[dst_offset + i] = metric_depth(wp.float32(src[i]), depth_scale, depth_min, depth_max)


@wp.kernel
def pack_depth_masked(
    src: wp.array(dtype=Any),
    mask: wp.array(dtype=wp.uint8),
    depth_scale: float,
    depth_min: float,
    depth_max: float,
    dst_offset: int,
    dst: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    d = metric_depth(wp.float32(src[i]), depth_scale, depth_min, depth_max)
    if mask[i] == wp.uint8(0):
        d = 0.0
    dst[dst_offset + i] = d


for _dtype in (wp.uint16, wp.int32, wp.float32, wp.float64):
    wp.overload(pack_depth, {"src": wp.array(dtype=_dtype)})
    wp.overload(pack_depth_masked, {"src": wp.array(dtype=_dtype)})


@wp.func
def cell_of(x: float) -> int:
    # clamped first, so that a wild coordinate cannot wrap around into the valid key range
    return int(wp.floor(wp.clamp(x, -1.0e9, 1.0e9)))


@wp.func
def touch_block(
    bx: int,
    by: int,
    bz: int,
    last: wp.uint64,
    max_blocks: int,
    stamp: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    slot_stamp: wp.array(dtype=wp.int32),
    range_errors: wp.array(dtype=wp.int32),
) -> wp.uint64:
    """Activate block (bx, by, bz) and stamp its slot; returns its key. `last` is the key this
    thread touched before: neighbouring pixels mostly fall in one block, so it is skipped."""
    if not coords_in_range(0, bx, by, bz):
        wp.atomic_add(range_errors, 0, 1)
        return last
    key = pack_key(0, bx, by, bz)
    if key == last:
        return key
    # a plain read first: most blocks are already resident, and a CAS on a hot slot from
    # thousands of threads would serialise
    slot = hash_find(table_keys, key)
    if slot < 0:
        slot = hash_insert(table_keys, table_values, counter, max_blocks, key)
    if slot >= 0:
        if slot_stamp[slot] != stamp:
            slot_stamp[slot] = stamp
    return key


@wp.func
def walk_segment(
    a: wp.vec3,
    b: wp.vec3,
    inv_block: float,
    last: wp.uint64,
    max_blocks: int,
    stamp: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    slot_stamp: wp.array(dtype=wp.int32),
    range_errors: wp.array(dtype=wp.int32),
) -> wp.uint64:
    """Touch every block the segment a-b (world metres) passes through (Amanatides-Woo)."""
    p0 = a * inv_block
    p1 = b * inv_block
    cell = wp.vec3i(cell_of(p0[0]), cell_of(p0[1]), cell_of(p0[2]))
    end = wp.vec3i(cell_of(p1[0]), cell_of(p1[1]), cell_of(p1[2]))
    seg = p1 - p0
    step = wp.vec3i(0, 0, 0)
    t_max = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    t_delta = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    for axis in range(3):
        if seg[axis] > 0.0:
            step[axis] = 1
            t_delta[axis] = 1.0 / seg[axis]
            t_max[axis] = (float(cell[axis]) + 1.0 - p0[axis]) / seg[axis]
        elif seg[axis] < 0.0:
            step[axis] = -1
            t_delta[axis] = -1.0 / seg[axis]
            t_max[axis] = (p0[axis] - float(cell[axis])) / (-seg[axis])
    key = touch_block(cell[0], cell[1], cell[2], last, max_blocks, stamp, table_keys, table_values, counter,
                      slot_stamp, range_errors)
    # exactly |end - start|_1 face crossings lead from the start cell to the end cell; the
    # step count comes from the integer cells, so float drift cannot make the walk run away
    n_steps = wp.abs(end[0] - cell[0]) + wp.abs(end[1] - cell[1]) + wp.abs(end[2] - cell[2])
    for _i in range(n_steps):
        axis = int(0)
        if t_max[1] < t_max[axis]:
            axis = 1
        if t_max[2] < t_max[axis]:
            axis = 2
        # float drift could pick an axis already at the end cell; take one that is not
        if cell[axis] == end[axis]:
            if cell[0] != end[0]:
                axis = 0
            elif cell[1] != end[1]:
                axis = 1
            else:
                axis = 2
        cell[axis] = cell[axis] + step[axis]
        t_max[axis] = t_max[axis] + t_delta[axis]
        key = touch_block(cell[0], cell[1], cell[2], key, max_blocks, stamp, table_keys, table_values, counter,
                          slot_stamp, range_errors)
    return key


RUN = wp.constant(8)


@wp.kernel
def activate_blocks(
    depth: wp.array(dtype=wp.float32),
    pixel_offsets: wp.array(dtype=wp.int32),
    run_offsets: wp.array(dtype=wp.int32),
    widths: wp.array(dtype=wp.int32),
    heights: wp.array(dtype=wp.int32),
    K_inv: wp.array(dtype=wp.mat33),
    R_c2w: wp.array(dtype=wp.mat33),
    cam_centre: wp.array(dtype=wp.vec3),
    num_views: int,
    pixel_stride: int,
    block_size: float,
    trunc: float,
    band: int,
    max_blocks: int,
    stamp: int,
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    slot_stamp: wp.array(dtype=wp.int32),
    range_errors: wp.array(dtype=wp.int32),
):
    """One thread per run of RUN sampled pixels along an image row, all views in one launch.
    Surface mode: the block of each back-projected point (the paper's I(b)). Band mode: every
    block the pixel's ray crosses between depths d - trunc and d + trunc (a 3D DDA, so no block
    the segment clips is missed; Open3D samples the segment instead)."""
    thread = wp.tid()
    c = view_of_pixel(run_offsets, num_views, thread)
    w = widths[c]
    cols = (w + pixel_stride - 1) / pixel_stride
    runs_per_row = (cols + RUN - 1) / RUN
    local = thread - run_offsets[c]
    row = local / runs_per_row
    col0 = (local - row * runs_per_row) * RUN
    v = row * pixel_stride
    Kc = K_inv[c]
    Rc = R_c2w[c]
    origin = cam_centre[c]
    row_start = pixel_offsets[c] + v * w
    inv_block = 1.0 / block_size
    last = EMPTY_KEY
    for k in range(RUN):
        col = col0 + k
        if col < cols:
            u = col * pixel_stride
            d = depth[row_start + u]
            if d > 0.0:
                ray = Rc * (Kc * wp.vec3(float(u), float(v), 1.0))
                if band == 0:
                    p = (origin + ray * d) * inv_block
                    last = touch_block(cell_of(p[0]), cell_of(p[1]), cell_of(p[2]), last, max_blocks, stamp,
                                       table_keys, table_values, counter, slot_stamp, range_errors)
                else:
                    last = walk_segment(origin + ray * wp.max(d - trunc, 0.0), origin + ray * (d + trunc),
                                        inv_block, last, max_blocks, stamp, table_keys, table_values, counter,
                                        slot_stamp, range_errors)


@wp.kernel
def gather_blocks(
    table_keys: wp.array(dtype=wp.uint64),
    table_values: wp.array(dtype=wp.int32),
    slot_stamp: wp.array(dtype=wp.int32),
    block_coords: wp.array(dtype=wp.vec3i),
    block_stamp: wp.array(dtype=wp.int32),
):
    """Dense per-block coordinates and stamps from the table (one thread per slot)."""
    s = wp.tid()
    b = table_values[s]
    if b < 0:
        return
    key = table_keys[s]
    if key == EMPTY_KEY:
        return
    c = unpack_key(key)
    block_coords[b] = wp.vec3i(c[1], c[2], c[3])
    block_stamp[b] = slot_stamp[s]


@wp.func
def nearer_observation(near: float, weight: float, phi: float) -> float:
    """The voxel's nearest observation after one more, phi: the smallest positive phi any view
    gave, else (no view saw the voxel in free space) the negative phi closest to zero.

    Free space is evidence (the voxel lies between a camera and the surface that camera saw);
    a negative value only says the voxel lies behind some surface, which at grazing views and
    in an object's shadow is the far side of that object, not the surface near the voxel. The
    running average mixes both kinds, and where they disagree its zero crossing moves off the
    surface by up to a few voxels with trunc = 8 voxels."""
    if weight <= 0.0:
        return phi
    if phi > 0.0:
        if near <= 0.0 or phi < near:
            return phi
        return near
    if near <= 0.0 and phi > near:
        return phi
    return near


SEGMENT = wp.constant(8)
vec_segment = wp.types.vector(length=8, dtype=wp.float32)


@wp.kernel
def integrate_voxels(
    depth: wp.array(dtype=wp.float32),
    pixel_offsets: wp.array(dtype=wp.int32),
    widths: wp.array(dtype=wp.int32),
    heights: wp.array(dtype=wp.int32),
    K: wp.array(dtype=wp.mat33),
    R_w2c: wp.array(dtype=wp.mat33),
    t_w2c: wp.array(dtype=wp.vec3),
    num_views: int,
    block_coords: wp.array(dtype=wp.vec3i),
    block_stamp: wp.array(dtype=wp.int32),
    only_stamp: int,
    stamp: int,
    resolution: int,
    voxel_size: float,
    trunc: float,
    max_weight: float,
    tsdf: wp.array(dtype=wp.float32),
    weight: wp.array(dtype=wp.float32),
    nearest: wp.array(dtype=wp.float32),
):
    """One thread per run of up to SEGMENT voxels along x of one block row; every view updates
    them in turn (Open3D's running average: phi = clamp((d - z) / trunc, -1, 1), observations
    with d - z < -trunc skipped). Walking the run steps the projected point by a constant, so
    the per-voxel cost is a few adds, two multiplies and the depth read; the running values stay
    in registers and each voxel is written once.

    `nearest` keeps, beside the average, the observation nearest the surface with free space
    first (nearer_observation); it depends on no view order, so it is deterministic on CUDA."""
    thread = wp.tid()
    segments = (resolution + SEGMENT - 1) / SEGMENT
    row = thread / segments
    x0 = (thread - row * segments) * SEGMENT
    count = wp.min(SEGMENT, resolution - x0)
    rr = resolution * resolution
    b = row / rr
    if only_stamp != 0:
        if block_stamp[b] != stamp:
            return
    in_block = row - b * rr
    ly = in_block % resolution
    lz = in_block / resolution
    bc = block_coords[b]
    first = b * rr * resolution + (lz * resolution + ly) * resolution + x0
    start = wp.vec3(
        (float(bc[0] * resolution + x0) + 0.5) * voxel_size,
        (float(bc[1] * resolution + ly) + 0.5) * voxel_size,
        (float(bc[2] * resolution + lz) + 0.5) * voxel_size,
    )
    f = vec_segment()
    w = vec_segment()
    near = vec_segment()
    for j in range(SEGMENT):
        if j < count:
            f[j] = tsdf[first + j]
            w[j] = weight[first + j]
            near[j] = nearest[first + j]
    changed = int(0)
    for c in range(num_views):
        Kc = K[c]
        Rc = R_w2c[c]
        q0 = Kc * (Rc * start + t_w2c[c])
        dq = Kc * (wp.vec3(Rc[0, 0], Rc[1, 0], Rc[2, 0]) * voxel_size)
        wc = widths[c]
        wf = float(wc)
        hf = float(heights[c])
        offset = pixel_offsets[c]
        for j in range(SEGMENT):
            q = q0 + dq * float(j)
            z = q[2]
            if j < count and z > 0.0:
                inv_z = 1.0 / z
                # nearest pixel: floor(x + 0.5); the bounds test runs in float first, so that
                # truncation sees only values in [0, size), where it equals floor
                xs = q[0] * inv_z + 0.5
                ys = q[1] * inv_z + 0.5
                if xs >= 0.0 and xs < wf and ys >= 0.0 and ys < hf:
                    ui = int(xs)
                    vi = int(ys)
                    d = depth[offset + vi * wc + ui]
                    s = d - z
                    if d > 0.0 and s >= -trunc:
                        phi = wp.min(s, trunc) / trunc
                        wj = w[j]
                        near[j] = nearer_observation(near[j], wj, phi)
                        f[j] = (f[j] * wj + phi) / (wj + 1.0)
                        w[j] = wp.min(wj + 1.0, max_weight)
                        changed = 1
    if changed != 0:
        for j in range(SEGMENT):
            if j < count:
                tsdf[first + j] = f[j]
                weight[first + j] = w[j]
                nearest[first + j] = near[j]


@wp.kernel
def read_status(counter: wp.array(dtype=wp.int32), range_errors: wp.array(dtype=wp.int32), status: wp.array(dtype=wp.int32)):
    """Blocks handed out, failed insertions, out-of-range samples: one array, one host read."""
    status[0] = counter[0]
    status[1] = counter[1]
    status[2] = range_errors[0]
