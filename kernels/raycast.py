"""Ray casting of pinhole depth images against one triangle mesh (wp.Mesh), all views in one launch.

Views of different sizes share one flat pixel buffer (kernels/pixel_views.py): view c owns pixels
[pixel_offsets[c], pixel_offsets[c + 1]), row-major inside the view, so a single launch covers
every pixel of every camera. Pixel centres sit at integer image coordinates (OpenCV / BOP): the
ray of pixel (u, v) is K^-1 (u, v, 1) in camera axes (x right, y down, z forward).

Outputs per pixel: z-depth along the optical axis (0 where the ray hits nothing), the instance
id of the hit face (-1 for background) and |cos| of the angle between the ray and the face
normal (0 for background), which the sensor model uses for grazing-angle dropout.
"""
import warp as wp

from .pixel_views import view_of_pixel

wp.set_module_options({"enable_backward": False})


@wp.kernel
def raycast_depth(
    mesh: wp.uint64,
    face_instance: wp.array[wp.int32],
    pixel_offsets: wp.array[wp.int32],
    widths: wp.array[wp.int32],
    K_inv: wp.array[wp.mat33],
    R_c2w: wp.array[wp.mat33],
    cam_origin: wp.array[wp.vec3],
    max_distance: float,
    depth: wp.array[wp.float32],
    instance: wp.array[wp.int32],
    cos_incidence: wp.array[wp.float32],
):
    pixel = wp.tid()
    c = view_of_pixel(pixel_offsets, widths.shape[0], pixel)
    local = pixel - pixel_offsets[c]
    w = widths[c]
    u = float(local % w)
    v = float(local / w)
    ray_cam = K_inv[c] * wp.vec3(u, v, 1.0)
    inv_len = 1.0 / wp.length(ray_cam)
    ray_world = R_c2w[c] * (ray_cam * inv_len)
    hit = wp.mesh_query_ray(mesh, cam_origin[c], ray_world, max_distance)
    if hit.result:
        depth[pixel] = hit.t * ray_cam[2] * inv_len
        instance[pixel] = face_instance[hit.face]
        cos_incidence[pixel] = wp.abs(wp.dot(hit.normal, ray_world))
    else:
        depth[pixel] = 0.0
        instance[pixel] = -1
        cos_incidence[pixel] = 0.0
