"""Batched ICP: refine the poses of many object instances against their canonical model clouds
at once (SDT-6D's final refinement, paper Sec. 3.6).

    result = batched_icp(scene_points, scene_batch, model_points, model_batch, T_init, ...)
    result.transformation (B, 4, 4) model -> world, result.fitness, result.inlier_rmse,
    result.iterations

Instance b owns the scene points with scene_batch == b and refines against model
instance_model[b] (default b); several instances may share a model. Each model cloud is indexed
once (sdt6d_warp.nearest.PointGridIndex, grouped by model) and the index is reused by every
instance of that model and every iteration. One iteration is one kernel launch for all instances
(kernels/icp.py: correspondences, reduction and rigid update per thread block); the host only
looks at the instances' convergence flags every `check_every` iterations.

Correspondence direction:
  correspondence="scene_to_model" (default): each scene point of the instance, mapped into the
    model frame by the current inverse pose, is matched to the nearest model point within
    max_correspondence_distance. The source is the scene, the target the model, so a model
    seen only partly is matched only where it was seen. In Open3D terms this is
    registration_icp(source = scene points, target = model cloud, init = T^-1) and T = the
    inverse of its result; fitness is inliers / scene points of the instance.
  correspondence="model_to_scene": each model point, moved by the current pose, is matched to
    the nearest scene point of the instance; Open3D's registration_icp(source = model,
    target = scene points, init = T) exactly, fitness = inliers / model points. Model points on
    the unseen side find scene points too when they lie within the distance, which biases the
    fit on partial views; use it to reproduce Open3D.
Point-to-plane uses the normals of the target: model_normals for scene_to_model, scene_normals
for model_to_scene; missing ones are estimated once by PCA (PointGridIndex.estimate_normals).

Stopping: Open3D's rule. An instance stops when fitness and inlier RMSE both changed by less
than `tolerance` in one iteration (tolerance=0 runs exactly max_iterations), or after
max_iterations updates. `iterations` counts the updates applied. fitness / inlier_rmse are those
of the returned pose. An instance without any correspondence keeps its pose, with fitness 0 and
inlier RMSE 0 (Open3D's values), never NaN; with one or two correspondences point-to-point only
translates, and a point-to-plane system that does not constrain all six degrees of freedom (a
flat patch) leaves the pose as it is. A correspondence is a pair within
max_correspondence_distance (inclusive): one distance for all instances, or (B,) one each.

Arrays in follow sdt6d_warp._arrays; results come back as the kind of `scene_points` (float32
poses, int32 iterations). Units are metres.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import warp as wp

from . import _arrays
from .kernels import icp as K
from .nearest import PointGridIndex, as_points, index_models
from .rigid import check_rigid

_METHODS = ("point_to_point", "point_to_plane")
_DIRECTIONS = ("scene_to_model", "model_to_scene")
_BLOCK_DIM = 256


class ICPResult(NamedTuple):
    transformation: Any  # (B, 4, 4) model -> world
    fitness: Any  # (B,) inlier correspondences / source points
    inlier_rmse: Any  # (B,)
    iterations: Any  # (B,) updates applied


def batched_icp(
    scene_points: Any,
    scene_batch: Any,
    model_points: Any,
    model_batch: Any,
    T_init: Any,
    instance_model: Any = None,
    model_normals: Any = None,
    max_iterations: int = 30,
    max_correspondence_distance: float = 0.02,
    method: str = "point_to_point",
    tolerance: float = 1e-6,
    *,
    correspondence: str = "scene_to_model",
    scene_normals: Any = None,
    normal_radius: float | None = None,
    check_every: int = 10,
) -> ICPResult:
    """Refine T_init (B, 4, 4, model -> world) of B instances; see the module docstring.

    scene_points (N, 3) world, scene_batch (N,) instance of each point in 0..B-1; model_points
    (M, 3) model frame, model_batch (M,) model of each point; instance_model (B,) model of each
    instance; model_normals (M, 3) / scene_normals (N, 3) optional target normals for
    point-to-plane; normal_radius the PCA radius when they are estimated (default: two grid
    cells of the cloud).
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if correspondence not in _DIRECTIONS:
        raise ValueError(f"correspondence must be one of {_DIRECTIONS}, got {correspondence!r}")
    if int(max_iterations) < 0:
        raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
    dist = np.asarray(_arrays.to_numpy(max_correspondence_distance) if not np.isscalar(max_correspondence_distance)
                      else max_correspondence_distance, dtype=np.float64)
    if dist.ndim > 1 or not (dist.size and np.all(dist > 0) and np.all(np.isfinite(dist))):
        raise ValueError(f"max_correspondence_distance must be a positive finite distance or one per instance, "
                         f"got {max_correspondence_distance}")
    if not float(tolerance) >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    if int(check_every) < 1:
        raise ValueError(f"check_every must be >= 1, got {check_every}")
    kind = _arrays.array_kind(scene_points)
    device = _arrays.normalize_device(_arrays.common_device(
        scene_points, scene_batch, model_points, model_batch, T_init, instance_model, model_normals,
        scene_normals, name="batched_icp inputs"))
    T = check_rigid(T_init, "T_init", stack=True)
    B = T.shape[0]
    if dist.ndim == 1 and dist.shape[0] != B:
        raise ValueError(f"max_correspondence_distance must be one distance or one per instance ({B}), "
                         f"got {dist.shape[0]}")
    max_d2 = np.broadcast_to(dist * dist, (B,)).astype(np.float32)
    model_index, inst_model = index_models(model_points, model_batch, instance_model, B, device)
    sb = _arrays.to_warp(scene_batch, wp.int32, device, "scene_batch")
    if sb.shape[0] != _shape0(scene_points):
        raise ValueError(f"scene_batch must have shape ({_shape0(scene_points)},), got {tuple(sb.shape)}")
    if B == 0:
        if sb.shape[0]:
            raise ValueError("scene_batch refers to instances but T_init is empty")
        empty = np.zeros((0, 4, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32)
        return ICPResult(*(_out(wp.array(a, device=device), kind) for a in empty))
    scene_index = PointGridIndex(scene_points, sb, B, device=device, names=("scene_points", "scene_batch"))
    model_to_scene = correspondence == "model_to_scene"

    with _arrays.torch_stream(device, scene_points, model_points, T_init):
        inst_model_wp = wp.array(inst_model.astype(np.int32), dtype=wp.int32)
        if model_to_scene:
            grid, target = scene_index.grid, scene_index.local_points()
            source = model_index.grouped_points()
            source_start = wp.empty(B, dtype=wp.int32)
            source_count = wp.empty(B, dtype=wp.int32)
            wp.launch(K.gather_int_kernel, dim=B, inputs=[model_index.group_start, inst_model_wp], outputs=[source_start])
            wp.launch(K.gather_int_kernel, dim=B, inputs=[model_index.group_count, inst_model_wp], outputs=[source_count])
            target_group = wp.array(np.arange(B, dtype=np.int32), dtype=wp.int32)
            normals_in, normals_name, target_index = scene_normals, "scene_normals", scene_index
        else:
            grid, target = model_index.grid, model_index.local_points()
            source = scene_index.grouped_points()
            source_start, source_count = scene_index.group_start, scene_index.group_count
            target_group = inst_model_wp
            normals_in, normals_name, target_index = model_normals, "model_normals", model_index
        normals = None
        if method == "point_to_plane":
            if normals_in is not None:
                normals = as_points(normals_in, device, normals_name, count=target_index.num_points)
            else:
                normals = target_index.estimate_normals(radius=normal_radius)
            if target.shape[0] == 0:
                normals = wp.zeros(1, dtype=wp.vec3)
        if target.shape[0] == 0:
            target = wp.zeros(1, dtype=wp.vec3)

        problem = K.IcpProblem()
        problem.grid = grid
        problem.target_local = target
        problem.target_normals = normals if normals is not None else wp.zeros(1, dtype=wp.vec3)
        problem.source_points = source
        problem.source_start = source_start
        problem.source_count = source_count
        problem.match_offset = wp.empty(B, dtype=wp.int32)  # one slot per (instance, source point)
        wp.utils.array_scan(source_count, problem.match_offset, inclusive=False)
        problem.target_group = target_group
        problem.model_to_scene = int(model_to_scene)
        problem.max_d2 = wp.array(max_d2, dtype=float)
        problem.tolerance = float(tolerance)
        problem.max_iterations = int(max_iterations)
        num_slots = int(source.shape[0]) if not model_to_scene else int(np.asarray(
            model_index.group_count.numpy(), dtype=np.int64)[inst_model].sum())
        state = K.IcpState()
        state.rotation = wp.array(T[:, :3, :3].astype(np.float32), dtype=wp.mat33)
        state.translation = wp.array(T[:, :3, 3].astype(np.float32), dtype=wp.vec3)
        state.fitness = wp.zeros(B, dtype=float)
        state.rmse = wp.zeros(B, dtype=float)
        state.iterations = wp.zeros(B, dtype=wp.int32)
        state.active = wp.ones(B, dtype=wp.int32)
        state.last_match = wp.full(max(num_slots, 1), value=-1, dtype=wp.int32)
        kernel = K.icp_point_to_point_step_kernel if method == "point_to_point" else K.icp_point_to_plane_step_kernel
        for step in range(int(max_iterations) + 1):
            wp.launch_tiled(kernel, dim=[B], inputs=[problem, step], outputs=[state], block_dim=_BLOCK_DIM)
            if step < max_iterations and (step + 1) % int(check_every) == 0 and not state.active.numpy().any():
                break
        poses = wp.empty(B, dtype=wp.mat44)
        wp.launch(K.poses_join_kernel, dim=B, inputs=[state.rotation, state.translation], outputs=[poses])
    return ICPResult(_out(poses, kind, (B, 4, 4)), _out(state.fitness, kind), _out(state.rmse, kind),
                     _out(state.iterations, kind))


def _shape0(x: Any) -> int:
    return int(x.shape[0]) if hasattr(x, "shape") else len(x)


def _out(a: wp.array, kind: str, shape: tuple | None = None) -> Any:
    out = _arrays.from_warp(a, kind)
    if shape is not None and kind != "warp":
        out = out.reshape(shape)
    return out
