"""Ground truth -> per-voxel training targets (paper Eq. 3 and 6, Sec. 3.6), vectorised.

`BatchGT` holds the batch's instances: model->world poses, class indices and the scene each
belongs to. From it:
  assign_voxels  every fine voxel's instance: the instance whose posed model surface is nearest
                 to the voxel centre, if within `object_distance` (else -1, background); one
                 nearest_surface query (a Warp hash-grid kernel) over all scenes, a query of scene
                 s only seeing the instances of scene s. Objectness target y = (instance >= 0)
                 (Eq. 6), class target = 1 + the instance's class (0 = background).
  roi_heatmap    H(p') of Eq. 3 at the coarse voxel centres: half the Gaussian of the distance to
                 the nearest instance centre (sigma_c) plus half the Gaussian of the distance to
                 the nearest posed model point (sigma_b), both within the voxel's scene.
  offset_targets the instance centre (the posed bounding-box centre of the model) minus the voxel
                 centre, metres.
No Python loop runs over voxels or instances.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..nearest import nearest_surface
from ..sparse.ops import voxel_centers
from ..sparse.tensor import SparseTensor
from .objects import ObjectSet


@dataclass
class BatchGT:
    poses: torch.Tensor  # (G, 4, 4) float32 model -> world
    classes: torch.Tensor  # (G,) int64 class index into ObjectSet.obj_ids
    sample: torch.Tensor  # (G,) int64 scene of each instance in the batch

    def __post_init__(self):
        g = self.poses.shape[0]
        if self.poses.shape != (g, 4, 4) or self.classes.shape != (g,) or self.sample.shape != (g,):
            raise ValueError(f"BatchGT: poses (G, 4, 4), classes (G,) and sample (G,) must agree, got "
                             f"{tuple(self.poses.shape)}, {tuple(self.classes.shape)}, {tuple(self.sample.shape)}")

    @property
    def num_instances(self) -> int:
        return self.poses.shape[0]

    def to(self, device) -> "BatchGT":
        return BatchGT(self.poses.to(device), self.classes.to(device), self.sample.to(device))

    @classmethod
    def from_scenes(cls, poses_per_scene, classes_per_scene, device="cpu") -> "BatchGT":
        """Lists (one entry per scene) of (G_s, 4, 4) poses and (G_s,) class indices."""
        poses = [np.asarray(p, np.float64).reshape(-1, 4, 4) for p in poses_per_scene]
        classes = [np.asarray(c, np.int64).reshape(-1) for c in classes_per_scene]
        sample = [np.full(len(p), s, np.int64) for s, p in enumerate(poses)]
        return cls(torch.as_tensor(np.concatenate(poses), dtype=torch.float32, device=device),
                   torch.as_tensor(np.concatenate(classes), device=device),
                   torch.as_tensor(np.concatenate(sample), device=device))

    def centres(self, objects: ObjectSet) -> torch.Tensor:
        """(G, 3) world centres: the pose applied to the model's bounding-box centre."""
        c = objects.centres.to(self.poses.device)[self.classes]
        return torch.einsum("gij,gj->gi", self.poses[:, :3, :3], c) + self.poses[:, :3, 3]


def _nearest(points: torch.Tensor, batch: torch.Tensor, gt: BatchGT, objects: ObjectSet, max_distance: float):
    device = points.device
    _, instance, distance = nearest_surface(
        points.float().contiguous(), objects.surface_points.to(device), objects.surface_batch.to(device),
        gt.poses.to(device), gt.classes.to(device=device, dtype=torch.int32),
        query_batch=batch.to(torch.int32).contiguous(), instance_sample=gt.sample.to(device=device, dtype=torch.int32),
        max_distance=max_distance)
    return instance.long(), distance


def assign_voxels(x: SparseTensor, gt: BatchGT, objects: ObjectSet, object_distance: float) -> torch.Tensor:
    """(N,) int64 instance of every voxel of x (index into gt), -1 for background."""
    if len(x) == 0 or gt.num_instances == 0:
        return torch.full((len(x),), -1, dtype=torch.long, device=x.device)
    instance, _ = _nearest(voxel_centers(x), x.indices[:, 0], gt, objects, object_distance)
    return instance


def class_targets(instance: torch.Tensor, gt: BatchGT) -> torch.Tensor:
    """(N,) int64: 0 for background, 1 + class of the assigned instance otherwise."""
    classes = gt.classes.to(instance.device)
    out = torch.zeros_like(instance)
    fg = instance >= 0
    out[fg] = classes[instance[fg]] + 1
    return out


def offset_targets(centres: torch.Tensor, instance: torch.Tensor, gt: BatchGT, objects: ObjectSet) -> torch.Tensor:
    """(N, 3) float32 metres: instance centre - voxel centre (zeros where instance < 0)."""
    inst_centres = gt.centres(objects).to(centres.device)
    out = torch.zeros((len(instance), 3), dtype=torch.float32, device=centres.device)
    fg = instance >= 0
    out[fg] = (inst_centres[instance[fg]].double() - centres[fg].double()).float()
    return out


def roi_heatmap(coarse: SparseTensor, gt: BatchGT, objects: ObjectSet, sigma_center: float,
                sigma_boundary: float) -> torch.Tensor:
    """(Nc,) float32 H(p') of Eq. 3 at the coarse voxel centres (sigmas in metres)."""
    n = len(coarse)
    device = coarse.device
    if n == 0 or gt.num_instances == 0:
        return torch.zeros(n, dtype=torch.float32, device=device)
    p = voxel_centers(coarse)
    batch = coarse.indices[:, 0].long()
    # centre term: nearest instance centre of the same scene (dense over instances: G is small)
    centres = gt.centres(objects).to(device).double()
    d2 = torch.cdist(p, centres).square()
    d2 = torch.where(batch[:, None] == gt.sample.to(device)[None, :], d2, torch.full_like(d2, float("inf")))
    centre_term = torch.exp(-d2.min(dim=1).values / sigma_center ** 2)
    # boundary term: nearest posed model point; beyond 4 sigma the Gaussian is below 1e-7
    _, boundary_distance = _nearest(p, batch, gt, objects, 4.0 * sigma_boundary)
    boundary_term = torch.exp(-boundary_distance.double().square() / sigma_boundary ** 2)
    return (0.5 * (centre_term + boundary_term)).float()
