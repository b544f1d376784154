"""Structured-light depth sensor model applied to ray-cast depth, all views in one launch.

Per pixel of the flat buffer (layout of kernels/raycast.py), from the clean z-depth and the
|cos| of the incidence angle:
  * grazing dropout: invalid below cos_hard, invalid with a probability rising linearly from 0 at
    cos_soft to 1 at cos_hard;
  * depth-edge dropout: with probability edge_dropout where a 4-neighbour differs by more than
    edge_jump * z or has no depth (mixed pixels at silhouettes);
  * projector shadow: invalid when the segment from the surface point to the view's projector
    position hits the scene (the projector cannot light it);
  * noise: Gaussian with sigma = (noise_base + noise_quadratic * z^2) / sqrt(max(cos, 0.1)),
    growing with distance as triangulation error does;
  * quantisation to uint16 counts of depth_scale_mm (the BOP depth_scale); 0 = invalid, and so is
    a depth beyond 65535 counts (it could not be stored).
Random numbers come from wp.rand_init(seed, pixel), so the output is deterministic per seed.
"""
import warp as wp

from .pixel_views import view_of_pixel

wp.set_module_options({"enable_backward": False})


@wp.kernel
def apply_sensor(
    clean_depth: wp.array[wp.float32],
    cos_incidence: wp.array[wp.float32],
    pixel_offsets: wp.array[wp.int32],
    widths: wp.array[wp.int32],
    K_inv: wp.array[wp.mat33],
    R_c2w: wp.array[wp.mat33],
    cam_origin: wp.array[wp.vec3],
    projector: wp.array[wp.vec3],
    scene_mesh: wp.uint64,
    cos_hard: float,
    cos_soft: float,
    edge_jump: float,
    edge_dropout: float,
    noise_base: float,
    noise_quadratic: float,
    depth_scale_mm: wp.float64,
    seed: int,
    depth: wp.array[wp.float32],
):
    pixel = wp.tid()
    z = clean_depth[pixel]
    if z <= 0.0:
        depth[pixel] = 0.0
        return
    state = wp.rand_init(seed, pixel)
    c = view_of_pixel(pixel_offsets, widths.shape[0], pixel)
    local = pixel - pixel_offsets[c]
    w = widths[c]
    h = (pixel_offsets[c + 1] - pixel_offsets[c]) / w
    u = local % w
    v = local / w
    cs = cos_incidence[pixel]
    keep = cs >= cos_hard
    if keep and cs < cos_soft:
        keep = wp.randf(state) >= (cos_soft - cs) / (cos_soft - cos_hard)
    if keep:
        edge = bool(False)
        if u > 0:
            zn = clean_depth[pixel - 1]
            edge = edge or zn <= 0.0 or wp.abs(zn - z) > edge_jump * z
        if u < w - 1:
            zn = clean_depth[pixel + 1]
            edge = edge or zn <= 0.0 or wp.abs(zn - z) > edge_jump * z
        if v > 0:
            zn = clean_depth[pixel - w]
            edge = edge or zn <= 0.0 or wp.abs(zn - z) > edge_jump * z
        if v < h - 1:
            zn = clean_depth[pixel + w]
            edge = edge or zn <= 0.0 or wp.abs(zn - z) > edge_jump * z
        if edge and wp.randf(state) < edge_dropout:
            keep = False
    if keep:
        point = cam_origin[c] + R_c2w[c] * (K_inv[c] * wp.vec3(float(u), float(v), 1.0)) * z
        to_projector = projector[c] - point
        dist = wp.length(to_projector)
        direction = to_projector / dist
        eps = 2.0e-4
        if wp.mesh_query_ray_anyhit(scene_mesh, point + direction * eps, direction, dist - 2.0 * eps):
            keep = False
    if not keep:
        depth[pixel] = 0.0
        return
    sigma = (noise_base + noise_quadratic * z * z) / wp.sqrt(wp.max(cs, 0.1))
    noisy = z + sigma * wp.randn(state)
    # the value a BOP file of this depth_scale holds, converted back exactly as
    # sample.depth_from_bop does (float64 counts * scale / 1000), so files round-trip bit for bit
    counts = wp.round(wp.float64(noisy) * wp.float64(1000.0) / depth_scale_mm)
    if counts <= wp.float64(0.0) or counts > wp.float64(65535.0):
        depth[pixel] = 0.0
    else:
        depth[pixel] = wp.float32(counts * depth_scale_mm / wp.float64(1000.0))
