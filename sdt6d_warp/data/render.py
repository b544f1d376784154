"""Multi-view pinhole depth rendering by ray casting (Warp wp.Mesh, CPU and CUDA).

A `MeshScene` wraps one triangle mesh (every part and the bin concatenated) and a per-face
instance id. `raycast_views` casts one ray per pixel of every camera in a single kernel launch,
views of different sizes packed into one flat buffer (see kernels/raycast.py), and keeps the
results on the scene's device; `render_depth` returns them as per-view numpy images.

Conventions (OpenCV / BOP): camera axes x right, y down, z forward; extrinsics are world->camera
4x4 matrices in metres; depth is the z coordinate in the camera frame (not the ray length), 0 where
nothing is hit; pixel centres lie at integer image coordinates, so pixel (u, v) = column u, row v
looks along K^-1 (u, v, 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from .._arrays import init_warp, normalize_device
from ..kernels import raycast as _raycast


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World->camera (4, 4) float64 for a camera at `eye` looking at `target`, OpenCV axes.

    The image's up direction (-y) is the projection of `up`. When the viewing direction is
    parallel to `up` (a camera straight above its target), world +y, or +x if that is parallel
    too, takes the place of `up` so that the result is still a proper rotation.
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError(f"look_at: eye and target coincide at {eye.tolist()}")
    forward /= norm
    for candidate in (np.asarray(up, dtype=np.float64).reshape(3), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        right = np.cross(forward, candidate)
        if np.linalg.norm(right) > 1e-6 * max(np.linalg.norm(candidate), 1e-12):
            break
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


class MeshScene:
    """One triangle mesh for ray casting, with an instance id per face.

    vertices (V, 3) in metres, faces (F, 3) int vertex indices, face_instance (F,) int32 (default
    0 for every face). The wp.Mesh (and its BVH) is built once here, on `device`.
    """

    def __init__(self, vertices, faces, face_instance=None, device: str = "cpu"):
        init_warp()
        self.device = normalize_device(device)
        vertices = np.asarray(vertices, dtype=np.float32)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise ValueError(f"vertices must have shape (V, 3) with V > 0, got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must have shape (F, 3) with F > 0, got {faces.shape}")
        if not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"faces must be integer vertex indices, got dtype {faces.dtype}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"faces index vertices outside [0, {len(vertices)}): range [{faces.min()}, {faces.max()}]")
        if face_instance is None:
            face_instance = np.zeros(len(faces), dtype=np.int32)
        face_instance = np.asarray(face_instance)
        if face_instance.shape != (len(faces),):
            raise ValueError(f"face_instance must have shape ({len(faces)},), got {face_instance.shape}")
        self.num_faces = len(faces)
        self.num_vertices = len(vertices)
        self.points = wp.array(vertices, dtype=wp.vec3, device=self.device)
        self.indices = wp.array(faces.astype(np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        self.face_instance = wp.array(face_instance.astype(np.int32), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)

    @classmethod
    def from_warp(cls, points: wp.array, indices: wp.array, face_instance: wp.array) -> "MeshScene":
        """Wrap Warp arrays already on one device (vec3 points, flat int32 indices, int32 per
        face) without copying them through the host."""
        if not (points.device == indices.device == face_instance.device):
            raise ValueError("points, indices and face_instance must live on one device")
        if indices.shape[0] != 3 * face_instance.shape[0]:
            raise ValueError(f"indices hold {indices.shape[0] // 3} faces, face_instance {face_instance.shape[0]}")
        self = cls.__new__(cls)
        self.device = str(points.device)
        self.points, self.indices, self.face_instance = points, indices, face_instance
        self.num_vertices, self.num_faces = points.shape[0], face_instance.shape[0]
        self.mesh = wp.Mesh(points=points, indices=indices)
        return self


@dataclass
class RenderedViews:
    """Ray-cast images of C views packed into flat buffers on the scene's device.

    View c occupies [pixel_offsets[c], pixel_offsets[c+1]) of each buffer, row-major (H_c, W_c).
    """

    depth: wp.array  # float32 z-depth in metres, 0 = no hit
    instance: wp.array  # int32 instance id, -1 = background
    cos_incidence: wp.array  # float32 |cos| between the ray and the hit face's normal, 0 = no hit
    pixel_offsets: np.ndarray  # (C + 1,) int64 on the host
    image_sizes: list  # [(W, H)] * C

    def split(self, flat: np.ndarray) -> list:
        """Cut a host copy of one flat buffer into per-view (H, W) images."""
        return [flat[self.pixel_offsets[c]:self.pixel_offsets[c + 1]].reshape(h, w)
                for c, (w, h) in enumerate(self.image_sizes)]


def _check_cameras(Ks, Ts_w2c, image_sizes):
    Ks = np.asarray(Ks, dtype=np.float64)
    Ts_w2c = np.asarray(Ts_w2c, dtype=np.float64)
    if Ks.ndim != 3 or Ks.shape[1:] != (3, 3):
        raise ValueError(f"Ks must have shape (C, 3, 3), got {Ks.shape}")
    if Ts_w2c.shape != (len(Ks), 4, 4):
        raise ValueError(f"Ts_w2c must have shape ({len(Ks)}, 4, 4) to match Ks, got {Ts_w2c.shape}")
    sizes = [tuple(int(x) for x in s) for s in image_sizes]
    if len(sizes) != len(Ks) or any(len(s) != 2 or s[0] <= 0 or s[1] <= 0 for s in sizes):
        raise ValueError(f"image_sizes must be {len(Ks)} positive (W, H) pairs, got {list(image_sizes)}")
    if len(Ks) == 0:
        raise ValueError("at least one camera is needed")
    return Ks, Ts_w2c, sizes


def camera_arrays(Ks, Ts_w2c, image_sizes, device: str):
    """Per-view launch inputs: pixel offsets (host, int64), and Warp arrays of widths, K^-1,
    camera->world rotations and camera centres on `device`."""
    Ks, Ts_w2c, sizes = _check_cameras(Ks, Ts_w2c, image_sizes)
    counts = np.array([w * h for w, h in sizes], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    if offsets[-1] >= 2**31:
        raise ValueError(f"{offsets[-1]} pixels in all views exceed the int32 pixel index")
    R = Ts_w2c[:, :3, :3]
    t = Ts_w2c[:, :3, 3]
    R_c2w = np.transpose(R, (0, 2, 1))
    origins = -np.einsum("cij,cj->ci", R_c2w, t)
    return dict(
        pixel_offsets=offsets,
        offsets=wp.array(offsets.astype(np.int32), dtype=wp.int32, device=device),
        widths=wp.array(np.array([w for w, _ in sizes], dtype=np.int32), dtype=wp.int32, device=device),
        K_inv=wp.array(np.linalg.inv(Ks).astype(np.float32), dtype=wp.mat33, device=device),
        R_c2w=wp.array(R_c2w.astype(np.float32), dtype=wp.mat33, device=device),
        origins=wp.array(origins.astype(np.float32), dtype=wp.vec3, device=device),
        sizes=sizes,
    )


def raycast_views(scene: MeshScene, Ks, Ts_w2c, image_sizes: Sequence, max_distance: float = 1.0e3) -> RenderedViews:
    """Cast every pixel of every view against `scene` in one launch; results stay on its device."""
    cams = camera_arrays(Ks, Ts_w2c, image_sizes, scene.device)
    n = int(cams["pixel_offsets"][-1])
    depth = wp.empty(n, dtype=wp.float32, device=scene.device)
    instance = wp.empty(n, dtype=wp.int32, device=scene.device)
    cos_incidence = wp.empty(n, dtype=wp.float32, device=scene.device)
    wp.launch(
        _raycast.raycast_depth, dim=n,
        inputs=[scene.mesh.id, scene.face_instance, cams["offsets"], cams["widths"], cams["K_inv"],
                cams["R_c2w"], cams["origins"], float(max_distance)],
        outputs=[depth, instance, cos_incidence], device=scene.device,
    )
    return RenderedViews(depth, instance, cos_incidence, cams["pixel_offsets"], cams["sizes"])


def render_depth(scene: MeshScene, Ks, Ts_w2c, image_sizes: Sequence, max_distance: float = 1.0e3):
    """Depth and instance images of C views: ([(H, W) float32 metres, 0 = no hit] * C,
    [(H, W) int32 instance id, -1 = background] * C), as numpy on the host."""
    views = raycast_views(scene, Ks, Ts_w2c, image_sizes, max_distance)
    return views.split(views.depth.numpy()), views.split(views.instance.numpy())
