"""Kernels that turn a settled pile into a renderable scene and measure per-view visibility.

`assemble_vertices` places every instance's class-mesh vertices in the world (one thread per
output vertex), so a scene mesh is one wp.Mesh build. `count_visibility` runs over the flat
pixel buffer of all views (layout of kernels/raycast.py) and counts, per (instance, view), the
pixels of the instance's unoccluded silhouette (its own mesh hit by the pixel ray, tested in its
model frame after a bounding-sphere check), those of them with a valid measured depth, and the
pixels where it is the first hit; it also grows the matching bounding boxes. These are BOP's
px_count_all / px_count_valid / px_count_visib and bbox_obj / bbox_visib. Integer atomics only,
so the counts are deterministic on every device.
"""
import warp as wp

from .pixel_views import view_of_pixel

wp.set_module_options({"enable_backward": False})


@wp.kernel
def assemble_vertices(
    class_vertices: wp.array[wp.vec3],
    source_vertex: wp.array[wp.int32],
    vertex_instance: wp.array[wp.int32],
    R_m2w: wp.array[wp.mat33],
    t_m2w: wp.array[wp.vec3],
    world_vertices: wp.array[wp.vec3],
):
    v = wp.tid()
    k = vertex_instance[v]
    world_vertices[v] = R_m2w[k] * class_vertices[source_vertex[v]] + t_m2w[k]


@wp.func
def grow_box(boxes: wp.array2d[wp.int32], row: int, u: int, v: int):
    wp.atomic_min(boxes, row, 0, u)
    wp.atomic_min(boxes, row, 1, v)
    wp.atomic_max(boxes, row, 2, u)
    wp.atomic_max(boxes, row, 3, v)


@wp.kernel
def count_visibility(
    instance: wp.array[wp.int32],
    measured_depth: wp.array[wp.float32],
    pixel_offsets: wp.array[wp.int32],
    widths: wp.array[wp.int32],
    K_inv: wp.array[wp.mat33],
    R_c2w: wp.array[wp.mat33],
    cam_origin: wp.array[wp.vec3],
    instance_mesh: wp.array[wp.uint64],
    R_m2w: wp.array[wp.mat33],
    t_m2w: wp.array[wp.vec3],
    bound_radius: wp.array[wp.float32],
    max_distance: float,
    px_all: wp.array2d[wp.int32],
    px_valid: wp.array2d[wp.int32],
    px_visib: wp.array2d[wp.int32],
    box_all: wp.array2d[wp.int32],
    box_visib: wp.array2d[wp.int32],
):
    pixel = wp.tid()
    num_views = widths.shape[0]
    c = view_of_pixel(pixel_offsets, num_views, pixel)
    local = pixel - pixel_offsets[c]
    w = widths[c]
    u = local % w
    v = local / w
    ray = R_c2w[c] * (K_inv[c] * wp.vec3(float(u), float(v), 1.0))
    ray = wp.normalize(ray)
    o = cam_origin[c]
    first = instance[pixel]
    valid = measured_depth[pixel] > 0.0
    if first >= 0:
        wp.atomic_add(px_visib, first, c, 1)
        grow_box(box_visib, first * num_views + c, u, v)
    for k in range(instance_mesh.shape[0]):
        hit = bool(k == first)
        if not hit:
            # ray vs bounding sphere, then the instance's own mesh in its model frame
            oc = t_m2w[k] - o
            along = wp.dot(oc, ray)
            r = bound_radius[k]
            if along > -r and wp.dot(oc, oc) - along * along <= r * r:
                Rt = wp.transpose(R_m2w[k])
                hit = wp.mesh_query_ray_anyhit(instance_mesh[k], Rt * (-oc), Rt * ray, max_distance)
        if hit:
            wp.atomic_add(px_all, k, c, 1)
            grow_box(box_all, k * num_views + c, u, v)
            if valid:
                wp.atomic_add(px_valid, k, c, 1)
