"""Settling parts into a bin pile by vertical ray-cast contact, two launches per dropped part.

A new part hangs above the pile at a candidate pose. It can be lowered along -z by the smallest of
  (a) the distance down from each of its surface samples to the bin or to a settled part, and
  (b) the distance up from each settled part's surface samples to the new part,
so that it just touches its support. Settled parts are queried through their class mesh in their
own frame (ray moved by the inverse pose), so no mesh is rebuilt while the pile grows; a
bounding-circle test in xy skips parts that cannot be under or over the ray.

`drop_distance` evaluates K candidate poses of the part at once: for candidate k, threads
[k * M, k * M + S) do (a) for its S samples and the next P = M - S threads do (b) for the P
samples of the settled parts. Minima go into drop[k] (pre-filled with the largest allowed drop)
by atomic_min, which is order-independent, so results are deterministic on CUDA too.
`place_part` keeps the candidate that ends lowest (its origin's final z; ties to the lower
index), the way a poured part rolls into a gap, and appends its world samples and pose.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def drop_distance(
    new_mesh: wp.uint64,
    new_radius: float,
    new_samples: wp.array[wp.vec3],
    candidate_R: wp.array[wp.mat33],
    candidate_t: wp.array[wp.vec3],
    num_settled: int,
    settled_mesh: wp.array[wp.uint64],
    settled_R: wp.array[wp.mat33],
    settled_t: wp.array[wp.vec3],
    settled_radius: wp.array[wp.float32],
    settled_points: wp.array[wp.vec3],
    num_settled_points: int,
    bin_mesh: wp.uint64,
    max_drop: float,
    drop: wp.array[wp.float32],
):
    tid = wp.tid()
    S = new_samples.shape[0]
    per_candidate = S + num_settled_points
    cand = tid / per_candidate
    local = tid - cand * per_candidate
    new_R = candidate_R[cand]
    new_t = candidate_t[cand]
    down = wp.vec3(0.0, 0.0, -1.0)
    best = max_drop
    if local < S:
        p = new_R * new_samples[local] + new_t
        hit = wp.mesh_query_ray(bin_mesh, p, down, best)
        if hit.result:
            best = wp.min(best, hit.t)
        for j in range(num_settled):
            c = settled_t[j]
            dx = p[0] - c[0]
            dy = p[1] - c[1]
            r = settled_radius[j]
            if dx * dx + dy * dy <= r * r:
                Rt = wp.transpose(settled_R[j])
                hit_j = wp.mesh_query_ray(settled_mesh[j], Rt * (p - c), Rt * down, best)
                if hit_j.result:
                    best = wp.min(best, hit_j.t)
    else:
        q = settled_points[local - S]
        dx = q[0] - new_t[0]
        dy = q[1] - new_t[1]
        if dx * dx + dy * dy > new_radius * new_radius:
            return
        Rt = wp.transpose(new_R)
        hit = wp.mesh_query_ray(new_mesh, Rt * (q - new_t), Rt * (-down), best)
        if hit.result:
            best = wp.min(best, hit.t)
    if best < max_drop:
        wp.atomic_min(drop, cand, best)


@wp.kernel
def place_part(
    new_mesh: wp.uint64,
    new_radius: float,
    new_samples: wp.array[wp.vec3],
    candidate_R: wp.array[wp.mat33],
    candidate_t: wp.array[wp.vec3],
    drop: wp.array[wp.float32],
    slot: int,
    settled_mesh: wp.array[wp.uint64],
    settled_R: wp.array[wp.mat33],
    settled_t: wp.array[wp.vec3],
    settled_radius: wp.array[wp.float32],
    settled_points: wp.array[wp.vec3],
):
    k = wp.tid()
    best = int(0)
    best_z = candidate_t[0][2] - drop[0]
    for cand in range(1, drop.shape[0]):
        z = candidate_t[cand][2] - drop[cand]
        if z < best_z:
            best_z = z
            best = cand
    R = candidate_R[best]
    t = candidate_t[best] - wp.vec3(0.0, 0.0, drop[best])
    settled_points[slot * new_samples.shape[0] + k] = R * new_samples[k] + t
    if k == 0:
        settled_mesh[slot] = new_mesh
        settled_R[slot] = R
        settled_t[slot] = t
        settled_radius[slot] = new_radius
