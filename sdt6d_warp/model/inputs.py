"""From depth views to the network's input: fusion, per-voxel features, and batching of scenes.

`SceneFuser` turns a multi-view sample (depths in metres, intrinsics, world->camera extrinsics)
into the fused representation the config asks for:
  "tsdf"  the sparse TSDF read-out P_sdf = (x, y, z, phi) of every observed voxel (paper Sec. 3.2,
          theta_tsdf = theta, truncation 8 theta), optionally limited to |phi| <= tsdf_max_abs_phi;
  "pc"    the union of the back-projected points of all views.
It also keeps the scene points that ICP refines against (the point cloud averaged per voxel of
theta). One SparseTSDF is reused across scenes (reset between them; its block table grows as a
scene needs).

`batch_scenes` voxelises several fused scenes into one SparseTensor (batch index per scene, each
scene with its own origin) with the channels the ModelConfig names (`ModelConfig.in_channels`):
  TSDF  phi ("phi"), or phi and log(1 + observation weight) ("phi_weight"). The TSDF's points are
        its voxel centres on the network's own grid, so one voxel holds one point and a centroid
        offset would be 0 in every voxel: the TSDF carries no offset channels.
  PC    log(1 + point count) and the centroid offset of the voxel's points from its centre, in
        units of theta (4 channels).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..sparse.ops import voxelize
from ..sparse.tensor import SparseTensor


@dataclass
class FusedScene:
    """One scene's fused input: points (P, 3) float32 world metres, point features (P, 2) (TSDF:
    phi and the observation weight of each voxel; None for PC), and icp_points (Q, 3) float32, the
    scene surface for refinement."""

    points: torch.Tensor
    point_features: torch.Tensor | None
    icp_points: torch.Tensor


class SceneFuser:
    """Fuses multi-view samples on one device (see the module docstring)."""

    def __init__(self, representation: str, voxel_size: float, device="cpu", tsdf_max_abs_phi: float = 1.0,
                 depth_max: float = 3.0):
        if representation not in ("tsdf", "pc"):
            raise ValueError(f"representation must be 'tsdf' or 'pc', got {representation!r}")
        self.representation = representation
        self.voxel_size = float(voxel_size)
        self.device = torch.device(device)
        self.tsdf_max_abs_phi = float(tsdf_max_abs_phi)
        self.depth_max = float(depth_max)
        self._volume = None

    def _tsdf(self):
        from ..tsdf import SparseTSDF

        if self._volume is None:
            self._volume = SparseTSDF(self.voxel_size, device=str(self.device))
        else:
            self._volume.reset()
        return self._volume

    def _depths(self, depths):
        return [torch.as_tensor(np.ascontiguousarray(d), device=self.device) for d in depths]

    def fuse(self, depths, Ks, T_w2c) -> FusedScene:
        """depths: C arrays (H, W) float32 metres (0 = none); Ks (C, 3, 3); T_w2c (C, 4, 4)."""
        from ..tsdf import fuse_point_cloud

        views = self._depths(depths)
        Ks = np.asarray(Ks, dtype=np.float64)
        T_w2c = np.asarray(T_w2c, dtype=np.float64)
        if self.representation == "pc":
            points = fuse_point_cloud(views, Ks, T_w2c, depth_scale=1.0, depth_max=self.depth_max).float()
            # the ICP cloud is the same points averaged per voxel (one back-projection, not two)
            cells, _, _ = voxelize(points, points, self.voxel_size, reduce="mean")
            return FusedScene(points, None, cells.features.float().contiguous())
        icp_points = fuse_point_cloud(views, Ks, T_w2c, depth_scale=1.0, depth_max=self.depth_max,
                                      voxel_size=self.voxel_size)
        volume = self._tsdf()
        volume.integrate_views(views, Ks, T_w2c, depth_scale=1.0, depth_max=self.depth_max)
        # P_sdf (x, y, z, phi) of the observed voxels, with each voxel's observation weight beside phi
        centres, phi, weight = volume.voxels()
        if self.tsdf_max_abs_phi < 1.0:
            keep = phi.abs() <= self.tsdf_max_abs_phi
            centres, phi, weight = centres[keep], phi[keep], weight[keep]
        features = torch.stack([phi, weight], dim=1).float().contiguous()
        return FusedScene(centres.float().contiguous(), features, icp_points.float())

    def fuse_sample(self, sample) -> FusedScene:
        """A MultiViewSample (data.sample) fused."""
        return self.fuse(sample.depths, sample.Ks, sample.T_w2c)


def batch_scenes(scenes: list[FusedScene], config) -> SparseTensor:
    """One SparseTensor over the scenes (batch index = position in the list) with the input channels
    of `config` (a ModelConfig: representation, voxel_size, tsdf_features)."""
    if not scenes:
        raise ValueError("batch_scenes needs at least one scene")
    representation, voxel_size = config.representation, config.voxel_size
    device = scenes[0].points.device
    points = torch.cat([s.points for s in scenes])
    batch = torch.cat([torch.full((len(s.points),), i, dtype=torch.int32, device=device) for i, s in enumerate(scenes)])
    if representation == "tsdf":
        if any(s.point_features is None or s.point_features.shape[1] != 2 for s in scenes):
            raise ValueError("batch_scenes: TSDF scenes need point_features (P, 2) of phi and weight (SceneFuser's)")
        phi_weight = torch.cat([s.point_features for s in scenes])
        if config.tsdf_features == "phi_weight":
            features = torch.stack([phi_weight[:, 0], torch.log1p(phi_weight[:, 1])], dim=1)
        else:
            features = phi_weight[:, :1]
        x, _, _ = voxelize(points, features, voxel_size, batch=batch, batch_size=len(scenes))
        return x
    x, point_to_voxel, _ = voxelize(points, None, voxel_size, batch=batch, batch_size=len(scenes),
                                    centroid_offset=True)
    count = torch.bincount(point_to_voxel, minlength=len(x)).to(x.features.dtype)
    return x.replace_feature(torch.cat([torch.log1p(count)[:, None], x.features], dim=1))
