"""Depth sensor model for synthetic scenes: what a structured-light camera would measure.

`SensorModel.apply` takes clean ray-cast views (render.RenderedViews) of a scene and returns the
measured depth in the same flat layout, on the scene's device, in one kernel launch
(kernels/synth_sensor.py describes each effect): grazing-angle and depth-edge dropout, projector
shadows, distance-dependent Gaussian noise and quantisation to the depth_scale. Invalid pixels
are 0, as in BOP depth images. The projector of each camera sits `projector_baseline` metres
along the camera's x axis.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import synth_sensor as _k
from .render import MeshScene, RenderedViews, camera_arrays


@dataclass(frozen=True)
class SensorModel:
    """Noise and dropout parameters; lengths in metres, depth_scale in millimetres (BOP)."""

    noise_base: float = 0.0002
    noise_quadratic: float = 0.0008  # sigma grows by 0.8 mm per m^2 of distance
    grazing_hard_deg: float = 82.0  # never measured beyond this incidence angle
    grazing_soft_deg: float = 70.0  # dropout starts here
    edge_jump: float = 0.02  # neighbour depth differing by > 2 % marks a depth edge
    edge_dropout: float = 0.5
    projector_baseline: float = 0.12
    depth_scale: float = 0.1  # mm per depth count (IPD's value)

    def __post_init__(self):
        if not 0.0 <= self.grazing_soft_deg < self.grazing_hard_deg <= 90.0:
            raise ValueError("SensorModel needs 0 <= grazing_soft_deg < grazing_hard_deg <= 90")
        if self.depth_scale <= 0:
            raise ValueError(f"SensorModel.depth_scale must be > 0, got {self.depth_scale}")
        if not 0.0 <= self.edge_dropout <= 1.0:
            raise ValueError(f"SensorModel.edge_dropout must be in [0, 1], got {self.edge_dropout}")

    def projector_positions(self, Ts_w2c) -> np.ndarray:
        """World positions (C, 3) of the projectors: baseline along each camera's x axis."""
        T = np.asarray(Ts_w2c, dtype=np.float64)
        R, t = T[:, :3, :3], T[:, :3, 3]
        centres = -np.einsum("cji,cj->ci", R, t)
        return centres + self.projector_baseline * R[:, 0, :]

    def apply(self, scene: MeshScene, views: RenderedViews, Ks, Ts_w2c, seed: int) -> wp.array:
        cams = camera_arrays(Ks, Ts_w2c, views.image_sizes, scene.device)
        proj = wp.array(self.projector_positions(Ts_w2c).astype(np.float32), dtype=wp.vec3, device=scene.device)
        out = wp.empty_like(views.depth)
        wp.launch(
            _k.apply_sensor, dim=views.depth.shape[0], device=scene.device,
            inputs=[views.depth, views.cos_incidence, cams["offsets"], cams["widths"], cams["K_inv"], cams["R_c2w"],
                    cams["origins"], proj, scene.mesh.id,
                    float(np.cos(np.radians(self.grazing_hard_deg))), float(np.cos(np.radians(self.grazing_soft_deg))),
                    float(self.edge_jump), float(self.edge_dropout), float(self.noise_base), float(self.noise_quadratic),
                    wp.float64(self.depth_scale), int(seed) & 0x7FFFFFFF],
            outputs=[out],
        )
        return out
