"""The multi-view sample shared by the dataset readers, the synthetic generator and training,
and the one place where BOP's millimetres become the library's metres.

A `MultiViewSample` holds one image group of one scene: C depth images (sizes may differ between
sensors), their intrinsics and world->camera extrinsics, and the N ground-truth objects of the
scene as model->world poses with their visibility in every view. Everything is in metres.

BOP files store lengths in millimetres (cam_t_w2c, cam_t_m2c, model vertices, models_info) and
depth as uint16 counts of `depth_scale` millimetres. The functions in the "BOP file boundary"
section below are the only code that converts between the two; they all go through `mm_to_m`
and `m_to_mm`, so the factor lives in one place.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

MM_PER_M = 1000.0


# --- BOP file boundary ------------------------------------------------------------------------

def mm_to_m(x):
    """Millimetres (BOP files) to metres (the library)."""
    return np.asarray(x, dtype=np.float64) / MM_PER_M


def m_to_mm(x):
    """Metres (the library) to millimetres (BOP files)."""
    return np.asarray(x, dtype=np.float64) * MM_PER_M


def pose_from_bop(R_flat, t_mm) -> np.ndarray:
    """4x4 rigid transform in metres from BOP's row-major 9-vector R and 3-vector t in mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R_flat, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = mm_to_m(np.asarray(t_mm, dtype=np.float64).reshape(3))
    return T


def pose_to_bop(T) -> tuple[list, list]:
    """BOP's (row-major R as 9 floats, t in mm as 3 floats) of a 4x4 transform in metres."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, :3].reshape(-1).tolist(), m_to_mm(T[:3, 3]).tolist()


def depth_from_bop(raw, depth_scale: float) -> np.ndarray:
    """float32 depth in metres (0 = invalid) from a BOP uint16 depth image (raw * depth_scale = mm)."""
    return mm_to_m(np.asarray(raw, dtype=np.float64) * float(depth_scale)).astype(np.float32)


def depth_to_bop(depth_m, depth_scale: float) -> np.ndarray:
    """uint16 BOP depth counts (round(mm / depth_scale)) of a depth image in metres; 0 stays 0.

    Raises when a depth does not fit in 16 bits at this scale, instead of clipping it.
    """
    counts = np.rint(m_to_mm(depth_m) / float(depth_scale))
    if counts.size and (counts.min() < 0 or counts.max() > np.iinfo(np.uint16).max):
        raise ValueError(
            f"depth range [{np.min(depth_m):.4f}, {np.max(depth_m):.4f}] m does not fit uint16 counts of "
            f"depth_scale={depth_scale} mm (max {np.iinfo(np.uint16).max * depth_scale / MM_PER_M:.3f} m)")
    return counts.astype(np.uint16)


def vertices_from_bop(vertices_mm) -> np.ndarray:
    """Model vertices in metres from BOP model units (mm)."""
    return mm_to_m(vertices_mm)


def symmetries_from_bop(syms) -> list:
    """BOP symmetry transformations (t in mm, as `symmetry.symmetry_transformations` returns them)
    with translations in metres."""
    return [{"R": np.asarray(s["R"], dtype=np.float64), "t": mm_to_m(np.asarray(s["t"]).reshape(3, 1))} for s in syms]


# --- the sample ------------------------------------------------------------------------------

@dataclass
class MultiViewSample:
    """One (scene, image group): C views and N ground-truth objects, in metres.

    depths: C arrays (H_c, W_c) float32, metres along the optical axis, 0 = no measurement.
    Ks: (C, 3, 3) float64 pinhole intrinsics (pixel centres at integer coordinates).
    T_w2c: (C, 4, 4) float64 world->camera extrinsics (BOP cam_R_w2c / cam_t_w2c), metres.
    sensors: C sensor names ('' for datasets with plain single-sensor file names).
    image_ids: C image ids (BOP im_id, or frame numbers).
    poses_m2w: (N, 4, 4) float64 model->world GT poses, metres.
    obj_ids: (N,) int64 object ids (BOP obj_id).
    visib_fract: (N, C) float64 visible fraction of each GT in each view (BOP scene_gt_info), NaN
        where the source does not give it.
    reference_view: index of the camera whose frame poses are scored in (e.g. IPD's photoneo).
    instance_masks: optional C arrays (H_c, W_c) int32: index into the N GTs of the object
        visible at each pixel, -1 for none (BOP mask_visib merged per view).
    """

    scene_id: int
    group_id: int
    depths: list
    Ks: np.ndarray
    T_w2c: np.ndarray
    sensors: list
    image_ids: list
    poses_m2w: np.ndarray
    obj_ids: np.ndarray
    visib_fract: np.ndarray
    reference_view: int = 0
    instance_masks: Optional[list] = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        C = len(self.depths)
        self.Ks = np.asarray(self.Ks, dtype=np.float64)
        self.T_w2c = np.asarray(self.T_w2c, dtype=np.float64)
        self.poses_m2w = np.asarray(self.poses_m2w, dtype=np.float64).reshape(-1, 4, 4)
        self.obj_ids = np.asarray(self.obj_ids, dtype=np.int64).reshape(-1)
        N = len(self.obj_ids)
        self.visib_fract = np.asarray(self.visib_fract, dtype=np.float64).reshape(N, C)
        if self.Ks.shape != (C, 3, 3):
            raise ValueError(f"Ks must have shape ({C}, 3, 3) for {C} depth maps, got {self.Ks.shape}")
        if self.T_w2c.shape != (C, 4, 4):
            raise ValueError(f"T_w2c must have shape ({C}, 4, 4) for {C} depth maps, got {self.T_w2c.shape}")
        if len(self.sensors) != C or len(self.image_ids) != C:
            raise ValueError(f"sensors and image_ids need {C} entries, got {len(self.sensors)} and {len(self.image_ids)}")
        if self.poses_m2w.shape[0] != N:
            raise ValueError(f"poses_m2w has {self.poses_m2w.shape[0]} poses for {N} obj_ids")
        if not 0 <= self.reference_view < C:
            raise ValueError(f"reference_view {self.reference_view} outside [0, {C})")
        for c, d in enumerate(self.depths):
            if not isinstance(d, np.ndarray) or d.ndim != 2 or d.dtype != np.float32:
                raise ValueError(f"depths[{c}] must be a 2-D float32 array in metres")
        if self.instance_masks is not None:
            if len(self.instance_masks) != C:
                raise ValueError(f"instance_masks needs {C} images, got {len(self.instance_masks)}")
            for c, m in enumerate(self.instance_masks):
                if m.shape != self.depths[c].shape:
                    raise ValueError(f"instance_masks[{c}] has shape {m.shape}, depth {self.depths[c].shape}")

    @property
    def num_views(self) -> int:
        return len(self.depths)

    @property
    def num_objects(self) -> int:
        return len(self.obj_ids)

    @property
    def image_sizes(self) -> list:
        """[(W, H)] per view."""
        return [(d.shape[1], d.shape[0]) for d in self.depths]

    def poses_m2c(self, view: Optional[int] = None) -> np.ndarray:
        """(N, 4, 4) model->camera poses in the frame of `view` (default: the reference view)."""
        c = self.reference_view if view is None else view
        return self.T_w2c[c] @ self.poses_m2w
