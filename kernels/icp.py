"""Batched ICP iteration kernels: one thread block per instance does the correspondence search,
the reduction of the normal equations and the rigid update, so an iteration is one launch for
all instances (sdt6d_warp.icp drives them).

Step `k` of an instance, with current pose T_k (model -> world):
  1. every thread takes a strided share of the instance's source points, maps each into the
     frame of the target grid, and finds the nearest target point within the correspondence
     distance (kernels/nearest.py grid_nearest);
  2. the block sums the inlier statistics (tile reductions, no float atomics, so the result does
     not depend on thread scheduling): count, squared distances and either the cross-covariance
     (point-to-point) or the 6x6 normal equations (point-to-plane);
  3. thread 0 records fitness and inlier RMSE of T_k, stops the instance when they changed by
     less than the tolerance since step k-1 (Open3D's relative_fitness / relative_rmse test) or
     when k == max_iterations, and otherwise writes T_{k+1}.
This is Open3D's registration_icp loop: max_iterations updates, max_iterations + 1 evaluations,
and the returned fitness/RMSE belong to the returned pose.

Direction (`model_to_scene`):
  0 (scene -> model): source = the instance's scene points, mapped into the model frame by
    T^-1; target = the instance's model cloud (grid built once per model). The update Delta
    is solved in the model frame for the world -> model map A = T^-1 (A <- Delta A), i.e.
    Open3D run with source = scene, target = model, init = T^-1. Robust to partial views:
    only what the sensor saw is matched.
  1 (model -> scene): source = the model cloud moved by T; target = the instance's scene points
    (grid built once per instance). T <- Delta T: Open3D's source = model, target = scene.
Point-to-point solves Kabsch/Umeyama via wp.svd3; point-to-plane linearises the rotation as
Open3D does (R = Rz(gamma) Ry(beta) Rx(alpha), about the target frame's origin) and solves the
6x6 system by Cholesky. Sums are formed in a local frame (model frame, or the world shifted by
the instance's translation) for float32 accuracy; the point-to-plane step is mapped back to the
target frame exactly, so each step equals Open3D's (up to float32 rounding).
"""
import warp as wp

from .nearest import INT_MAX, PointGrid, grid_nearest_local

wp.set_module_options({"enable_backward": False})

mat66 = wp.types.matrix(shape=(6, 6), dtype=float)
vec6 = wp.types.vector(length=6, dtype=float)


@wp.struct
class IcpProblem:
    """What stays fixed over the iterations."""
    grid: PointGrid  # target points, grouped by model (scene_to_model) or instance (model_to_scene)
    target_local: wp.array(dtype=wp.vec3)  # target points relative to their group's origin
    target_normals: wp.array(dtype=wp.vec3)  # point-to-plane only (original target order)
    source_points: wp.array(dtype=wp.vec3)  # grouped: instance b uses source_start[b] + 0..count-1
    source_start: wp.array(dtype=wp.int32)
    source_count: wp.array(dtype=wp.int32)
    match_offset: wp.array(dtype=wp.int32)  # first last_match slot of each instance
    target_group: wp.array(dtype=wp.int32)
    model_to_scene: int
    max_d2: wp.array(dtype=float)  # per instance: the squared correspondence distance
    tolerance: float
    max_iterations: int


@wp.struct
class IcpState:
    rotation: wp.array(dtype=wp.mat33)  # model -> world
    translation: wp.array(dtype=wp.vec3)
    fitness: wp.array(dtype=float)
    rmse: wp.array(dtype=float)
    iterations: wp.array(dtype=wp.int32)
    active: wp.array(dtype=wp.int32)
    last_match: wp.array(dtype=wp.int32)  # previous match of every (instance, source point)


@wp.func
def grid_shift(t: wp.vec3, grid_origin: wp.vec3, model_to_scene: int) -> wp.vec3:
    """Offset from the solve frame to the target grid's local frame (points relative to the
    group origin). Both frames hold small coordinates, so float32 distances stay accurate for
    instances far from the world origin; t - origin is exact when they are close."""
    if model_to_scene != 0:
        return t - grid_origin
    return -grid_origin


@wp.func
def instance_setup(problem: IcpProblem, state: IcpState, b: int):
    """Pose, target group, source range, first match slot and grid shift of instance b."""
    R = state.rotation[b]
    t = state.translation[b]
    g = problem.target_group[b]
    start = problem.source_start[b]
    end = start + problem.source_count[b]
    slot0 = problem.match_offset[b] - start
    shift = grid_shift(t, problem.grid.group_origin[g], problem.model_to_scene)
    return R, t, g, start, end, slot0, shift


@wp.func
def correspondence(problem: IcpProblem, state: IcpState, b: int, j: int, slot: int, R: wp.mat33, t: wp.vec3,
                   g: int, shift: wp.vec3):
    """Source point j in the solve frame (model frame, or world - t), its nearest target point
    in that frame and the squared distance; idx = INT_MAX when none is within the radius.

    The search is seeded with the previous iteration's match: its distance under the current
    pose bounds the search ball, which then holds only a few cells. The answer is the same as
    a cold search (same order on ties)."""
    x = problem.source_points[j]
    src = wp.transpose(R) * (x - t)
    if problem.model_to_scene != 0:
        src = R * x
    query = src + shift
    d2 = problem.max_d2[b]
    idx = INT_MAX
    prev = state.last_match[slot]
    if prev >= 0:
        e = problem.target_local[prev] - query
        d_prev = wp.dot(e, e)
        if d_prev <= d2:
            d2 = d_prev
            idx = prev
    d2, idx = grid_nearest_local(problem.grid, g, query, d2, idx)
    dst = wp.vec3(0.0)
    if idx == INT_MAX:
        state.last_match[slot] = -1
    else:
        state.last_match[slot] = idx
        dst = problem.target_local[idx] - shift
    return idx, d2, src, dst


@wp.func
def record_and_check(problem: IcpProblem, state: IcpState, b: int, n: int, sum_d2: float, step: int) -> bool:
    """Store fitness/RMSE of the current pose; True when the instance must take another step."""
    count = problem.source_count[b]
    fit = float(0.0)
    if count > 0:
        fit = float(n) / float(count)
    err = float(0.0)
    if n > 0:
        err = wp.sqrt(sum_d2 / float(n))
    prev_fit = state.fitness[b]
    prev_err = state.rmse[b]
    state.fitness[b] = fit
    state.rmse[b] = err
    tol = problem.tolerance
    if step > 0 and wp.abs(fit - prev_fit) < tol and wp.abs(err - prev_err) < tol:
        state.active[b] = 0
        return False
    if step >= problem.max_iterations:
        state.active[b] = 0
        return False
    return True


@wp.func
def apply_update(problem: IcpProblem, state: IcpState, b: int, Rd: wp.mat33, td: wp.vec3, step: int):
    """Compose the local-frame update x -> Rd x + td with the instance's pose."""
    R = state.rotation[b]
    t = state.translation[b]
    if problem.model_to_scene != 0:
        state.rotation[b] = Rd * R
        state.translation[b] = td + t
    else:
        Rn = R * wp.transpose(Rd)
        state.rotation[b] = Rn
        state.translation[b] = t - Rn * td
    state.iterations[b] = step + 1


@wp.func
def rodrigues(w: wp.vec3) -> wp.mat33:
    angle = wp.length(w)
    K = wp.skew(w)
    if angle < 1.0e-12:
        return wp.identity(3, dtype=float) + K
    a = wp.sin(angle) / angle
    b = (1.0 - wp.cos(angle)) / (angle * angle)
    return wp.identity(3, dtype=float) + a * K + b * (K * K)


@wp.func
def refine_kabsch(R0: wp.mat33, H: wp.mat33) -> wp.mat33:
    """Newton steps on tr(R H) over rotations, from the wp.svd3 estimate R0. wp.svd3 is a fast
    approximate SVD (about 1e-5 rad off on real ICP data); two steps reach float32 accuracy.
    With M = R H, the gradient is (M12 - M21, M20 - M02, M01 - M10) and the Hessian
    sym(M) - tr(M) I; a step that the Hessian does not support is skipped."""
    R = R0
    for _it in range(2):
        M = R * H
        g = wp.vec3(M[1, 2] - M[2, 1], M[2, 0] - M[0, 2], M[0, 1] - M[1, 0])
        A = wp.identity(3, dtype=float) * (M[0, 0] + M[1, 1] + M[2, 2]) - 0.5 * (M + wp.transpose(M))
        det = wp.determinant(A)
        scale = A[0, 0] + A[1, 1] + A[2, 2]
        if det > 1.0e-12 * scale * scale * scale:
            R = rodrigues(wp.inverse(A) * g) * R
    return R


@wp.kernel
def icp_point_to_point_step_kernel(problem: IcpProblem, step: int, state: IcpState):
    b, lane = wp.tid()
    if state.active[b] == 0:
        return
    R, t, g, start, end, slot0, shift = instance_setup(problem, state, b)
    n = int(0)
    sum_d2 = float(0.0)
    sum_src = wp.vec3(0.0)
    sum_dst = wp.vec3(0.0)
    sum_cross = wp.mat33(0.0)
    for j in range(start + lane, end, wp.block_dim()):
        idx, d2, src, dst = correspondence(problem, state, b, j, slot0 + j, R, t, g, shift)
        if idx != INT_MAX:
            n += 1
            sum_d2 += d2
            sum_src += src
            sum_dst += dst
            sum_cross += wp.outer(src, dst)
    tn = wp.tile_sum(wp.tile(n))
    td2 = wp.tile_sum(wp.tile(sum_d2))
    ts = wp.tile_sum(wp.tile(sum_src, preserve_type=True))
    tdst = wp.tile_sum(wp.tile(sum_dst, preserve_type=True))
    tc = wp.tile_sum(wp.tile(sum_cross, preserve_type=True))
    if lane != 0:
        return
    n_all = tn[0]
    if not record_and_check(problem, state, b, n_all, td2[0], step):
        return
    Rd = wp.identity(3, dtype=float)
    tdelta = wp.vec3(0.0)
    if n_all > 0:
        inv_n = 1.0 / float(n_all)
        mean_src = ts[0] * inv_n
        mean_dst = tdst[0] * inv_n
        if n_all >= 3:
            # H = sum (s - ms)(d - md)^T; H = U S V^T; R = V diag(1, 1, det(V U^T)) U^T
            H = tc[0] - wp.outer(mean_src, mean_dst) * float(n_all)
            U = wp.mat33()
            S = wp.vec3()
            V = wp.mat33()
            wp.svd3(H, U, S, V)
            D = wp.identity(3, dtype=float)
            if wp.determinant(V * wp.transpose(U)) < 0.0:
                D[2, 2] = -1.0
            Rd = refine_kabsch(V * D * wp.transpose(U), H)
        tdelta = mean_dst - Rd * mean_src
    apply_update(problem, state, b, Rd, tdelta, step)


@wp.func
def solve_spd6(A: mat66, rhs: vec6):
    """Cholesky solve of a symmetric positive definite 6x6 system; ok = False when a pivot is
    not positive (relative to the diagonal), i.e. the geometry does not constrain all six
    degrees of freedom."""
    L = mat66(0.0)
    scale = float(0.0)
    for i in range(6):
        scale = wp.max(scale, A[i, i])
    ok = scale > 0.0
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 1.0e-10 * scale:
            ok = False
            s = 1.0
        ljj = wp.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, 6):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / ljj
    y = vec6(0.0)
    for i in range(6):
        v = rhs[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    x = vec6(0.0)
    for ii in range(6):
        i = 5 - ii
        v = y[i]
        for k in range(i + 1, 6):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]
    return x, ok


@wp.func
def euler_zyx(a: float, b: float, c: float) -> wp.mat33:
    """Rz(c) Ry(b) Rx(a), Open3D's TransformVector6dToMatrix4d."""
    ca = wp.cos(a)
    sa = wp.sin(a)
    cb = wp.cos(b)
    sb = wp.sin(b)
    cc = wp.cos(c)
    sc = wp.sin(c)
    Rx = wp.mat33(1.0, 0.0, 0.0, 0.0, ca, -sa, 0.0, sa, ca)
    Ry = wp.mat33(cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb)
    Rz = wp.mat33(cc, -sc, 0.0, sc, cc, 0.0, 0.0, 0.0, 1.0)
    return Rz * Ry * Rx


@wp.kernel
def icp_point_to_plane_step_kernel(problem: IcpProblem, step: int, state: IcpState):
    b, lane = wp.tid()
    if state.active[b] == 0:
        return
    R, t, g, start, end, slot0, shift = instance_setup(problem, state, b)
    n = int(0)
    sum_d2 = float(0.0)
    # J = [s x n, n], residual r = (s - d) . n; JTJ = [[A_rr, A_rt], [A_rt^T, A_tt]]
    A_rr = wp.mat33(0.0)
    A_rt = wp.mat33(0.0)
    A_tt = wp.mat33(0.0)
    g_r = wp.vec3(0.0)
    g_t = wp.vec3(0.0)
    for j in range(start + lane, end, wp.block_dim()):
        idx, d2, src, dst = correspondence(problem, state, b, j, slot0 + j, R, t, g, shift)
        if idx != INT_MAX:
            nrm = problem.target_normals[idx]
            r = wp.dot(src - dst, nrm)
            c = wp.cross(src, nrm)
            n += 1
            sum_d2 += d2
            A_rr += wp.outer(c, c)
            A_rt += wp.outer(c, nrm)
            A_tt += wp.outer(nrm, nrm)
            g_r += c * r
            g_t += nrm * r
    tn = wp.tile_sum(wp.tile(n))
    td2 = wp.tile_sum(wp.tile(sum_d2))
    t_rr = wp.tile_sum(wp.tile(A_rr, preserve_type=True))
    t_rt = wp.tile_sum(wp.tile(A_rt, preserve_type=True))
    t_tt = wp.tile_sum(wp.tile(A_tt, preserve_type=True))
    t_gr = wp.tile_sum(wp.tile(g_r, preserve_type=True))
    t_gt = wp.tile_sum(wp.tile(g_t, preserve_type=True))
    if lane != 0:
        return
    n_all = tn[0]
    if not record_and_check(problem, state, b, n_all, td2[0], step):
        return
    Rd = wp.identity(3, dtype=float)
    tdelta = wp.vec3(0.0)
    if n_all > 0:
        rr = t_rr[0]
        rt = t_rt[0]
        tt = t_tt[0]
        gr = t_gr[0]
        gt = t_gt[0]
        A = mat66(0.0)
        rhs = vec6(0.0)
        for i in range(3):
            rhs[i] = -gr[i]
            rhs[i + 3] = -gt[i]
            for k in range(3):
                A[i, k] = rr[i, k]
                A[i, k + 3] = rt[i, k]
                A[i + 3, k] = rt[k, i]
                A[i + 3, k + 3] = tt[i, k]
        x, ok = solve_spd6(A, rhs)
        if ok:
            omega = wp.vec3(x[0], x[1], x[2])
            Rd = euler_zyx(x[0], x[1], x[2])
            t_lin = wp.vec3(x[3], x[4], x[5])
            if problem.model_to_scene != 0:
                # the step Open3D takes about the world origin, expressed in the local frame
                # (world - t): t_world = t_lin - omega x t, t_local = Rd t + t_world - t
                t_world = t_lin - wp.cross(omega, t)
                tdelta = Rd * t + t_world - t
            else:
                tdelta = t_lin
    apply_update(problem, state, b, Rd, tdelta, step)


@wp.kernel
def gather_int_kernel(values: wp.array(dtype=wp.int32), index: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = values[index[i]]


@wp.kernel
def poses_join_kernel(rotation: wp.array(dtype=wp.mat33), translation: wp.array(dtype=wp.vec3), poses: wp.array(dtype=wp.mat44)):
    b = wp.tid()
    R = rotation[b]
    t = translation[b]
    poses[b] = wp.mat44(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        0.0, 0.0, 0.0, 1.0,
    )
