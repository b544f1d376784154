"""Scenes for the training loop: datasets over generated and BOP scenes, augmentation, batching.

A dataset item is a `TrainScene`: a MultiViewSample (metres, world frame) and its class indices.
`SyntheticScenes` generates scene k of a seed on the fly (on the GPU where the generator runs
there); `BopScenes` reads the multi-view groups of a BOP split. Both are torch Datasets, so a
DataLoader with workers can prepare them; fusion runs in the main process on the training device
(`Batcher`), where the sparse TSDF kernels are fast.

Augmentation is keyed by (seed, epoch, item): the same run draws the same augmentation, which is
what makes a resumed run reproduce an uninterrupted one. Depth noise and view dropout change the
depth maps before fusion. The world rotation A (about z, plus a small tilt) moves the GT poses to
A T and must give the network exactly what inference would give for views taken in that world:
- TSDF: the views are fused in the augmented world (extrinsics T_w2c A^-1), so the voxel grid is
  the augmented world's grid, as at inference. Rotating a fused TSDF's voxel centres instead and
  voxelising them again merges voxels (13 % of a 2 mm bin) and leaves them off their centres.
- PC: the fused points are rotated (exact: back-projection commutes with a rigid motion), so the
  voxelisation happens after the rotation in both cases.
The disk cache (data.cache_dir) therefore holds unaugmented scenes only: every PC scene, and the
TSDF scenes of validation or of training without world rotation.
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from sdt6d_warp._io import atomic_write_bytes
from sdt6d_warp.data.sample import MultiViewSample
from sdt6d_warp.model.inputs import FusedScene, SceneFuser, batch_scenes
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.targets import BatchGT
from sdt6d_warp.sparse.tensor import SparseTensor

from .config import DataConfig, ModelConfig


@dataclass
class TrainScene:
    sample: MultiViewSample
    classes: np.ndarray  # (G,) class index of each GT
    key: str  # identifies the scene (cache key, error messages)


def part_library(config: DataConfig):
    from sdt6d_warp.data.parts import PartLibrary

    return PartLibrary(config.parts)


class SyntheticScenes(Dataset):
    """Scenes 0..count-1 of the generator stream seeded by `seed`."""

    def __init__(self, config: DataConfig, seed: int, count: int, device: str = "cpu", library=None):
        from sdt6d_warp.data.synth import CameraRig, SceneGenerator

        self.config, self.seed, self.count = config, int(seed), int(count)
        self.library = library if library is not None else part_library(config)
        rig = CameraRig(num_cameras=config.cameras, image_sizes=(tuple(config.image_size),))
        self.generator = SceneGenerator(library=self.library, rig=rig, num_objects=tuple(config.num_objects),
                                        device=device)
        self.objects_lookup = {p.obj_id: c for c, p in enumerate(self.library.parts)}

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> TrainScene:
        if not 0 <= index < self.count:
            raise IndexError(index)
        sample = self.generator.generate(self.seed, scene_index=index).sample
        classes = np.array([self.objects_lookup[int(o)] for o in sample.obj_ids], dtype=np.int64)
        return TrainScene(sample, classes, f"synth-{self.seed}-{index}")


class ReaderScenes(Dataset):
    """TrainScenes over a dataset reader's samples (BOP, MV-YCB): ground truth of objects the model
    does not know is left out (visibly: the sample's lists shrink), the rest gets class indices."""

    source = "reader"

    def __init__(self, dataset, split: str, objects: ObjectSet):
        self.dataset, self.split, self.objects = dataset, split, objects

    def __len__(self) -> int:
        return len(self.dataset)

    def key(self, sample: MultiViewSample) -> str:
        return f"{self.source}-{self.split}-{sample.scene_id}-{sample.group_id}"

    def __getitem__(self, index: int) -> TrainScene:
        sample = self.dataset[index]
        known = np.isin(sample.obj_ids, self.objects.obj_ids)
        if not known.all():
            sample = _drop_gts(sample, known)
        return TrainScene(sample, self.objects.class_of(sample.obj_ids), self.key(sample))


class BopScenes(ReaderScenes):
    """The multi-view groups of one split of a BOP dataset."""

    source = "bop"

    def __init__(self, config: DataConfig, split: str, objects: ObjectSet):
        from sdt6d_warp.data.bop import BopDataset

        super().__init__(BopDataset(config.root, split=split, sensors=config.sensors), split, objects)


def _drop_gts(sample: MultiViewSample, keep: np.ndarray) -> MultiViewSample:
    masks = None
    if sample.instance_masks is not None:
        remap = np.full(len(keep) + 1, -1, np.int32)
        remap[np.flatnonzero(keep)] = np.arange(int(keep.sum()), dtype=np.int32)
        masks = [remap[m] for m in sample.instance_masks]
    return replace(sample, poses_m2w=sample.poses_m2w[keep], obj_ids=sample.obj_ids[keep],
                   visib_fract=sample.visib_fract[keep], instance_masks=masks)


def collate_scenes(items: list[TrainScene]) -> list[TrainScene]:
    return list(items)


# ----------------------------------------------------------------------------------------------
# augmentation
# ----------------------------------------------------------------------------------------------
def _rng(seed: int, epoch: int, key: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}/{epoch}/{key}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def world_transform(config: DataConfig, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) the augmentation's world rotation: about z, then a tilt about a horizontal axis."""
    A = np.eye(4)
    if config.rotate_z:
        A[:3, :3] = _axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
    if config.tilt_deg > 0:
        phi = rng.uniform(0, 2 * np.pi)
        tilt = _axis_angle(np.array([math.cos(phi), math.sin(phi), 0.0]), math.radians(rng.uniform(0, config.tilt_deg)))
        A[:3, :3] = tilt @ A[:3, :3]
    return A


def augment_views(sample: MultiViewSample, config: DataConfig, rng: np.random.Generator) -> MultiViewSample:
    """View dropout and depth noise (before fusion)."""
    views = list(range(sample.num_views))
    if config.view_dropout > 0 and sample.num_views > config.min_views:
        others = [v for v in views if v != sample.reference_view]
        kept = [v for v in others if rng.random() >= config.view_dropout]
        need = max(config.min_views - 1, 0)
        if len(kept) < need:
            kept = sorted(rng.choice(others, size=need, replace=False).tolist())
        views = sorted([sample.reference_view] + kept)
    depths = [sample.depths[v] for v in views]
    if config.depth_noise > 0:
        depths = [np.where(d > 0, d + rng.normal(0, config.depth_noise, d.shape).astype(np.float32), 0).astype(np.float32)
                  for d in depths]
    if views == list(range(sample.num_views)) and config.depth_noise == 0:
        return sample
    pick = lambda seq: [seq[v] for v in views]  # noqa: E731
    return replace(sample, depths=depths, Ks=sample.Ks[views], T_w2c=sample.T_w2c[views], sensors=pick(sample.sensors),
                   image_ids=pick(sample.image_ids), visib_fract=sample.visib_fract[:, views],
                   reference_view=views.index(sample.reference_view),
                   instance_masks=None if sample.instance_masks is None else pick(sample.instance_masks))


def move_world(sample: MultiViewSample, A: np.ndarray) -> MultiViewSample:
    """The same views in the world moved by A (4, 4): extrinsics T_w2c A^-1, poses A T."""
    return replace(sample, T_w2c=sample.T_w2c @ np.linalg.inv(A), poses_m2w=A @ sample.poses_m2w)


def transform_fused(scene: FusedScene, A: np.ndarray) -> FusedScene:
    """A fused point cloud moved by A (4, 4); exact for the point cloud only (see the docstring)."""
    R = torch.as_tensor(A[:3, :3], dtype=torch.float64, device=scene.points.device)
    t = torch.as_tensor(A[:3, 3], dtype=torch.float64, device=scene.points.device)
    move = lambda p: (p.double() @ R.T + t).float()  # noqa: E731
    return FusedScene(move(scene.points), scene.point_features, move(scene.icp_points))


# ----------------------------------------------------------------------------------------------
# batching
# ----------------------------------------------------------------------------------------------
@dataclass
class Batch:
    x: SparseTensor
    gt: BatchGT
    fused: list[FusedScene]
    scenes: list[TrainScene]
    poses: list[np.ndarray]  # per scene, the GT poses in the (augmented) world frame
    transforms: list[np.ndarray]  # per scene, the augmentation's world transform (identity in validation)

    @property
    def keys(self) -> list[str]:
        return [s.key for s in self.scenes]


class Batcher:
    """TrainScenes -> Batch on the training device: fusion (cached where allowed), augmentation,
    voxelisation and the batched GT."""

    def __init__(self, model_config: ModelConfig, data_config: DataConfig, device, seed: int = 0):
        self.model_config, self.data_config = model_config, data_config
        self.device = torch.device(device)
        self.seed = int(seed)
        self.fuser = SceneFuser(model_config.representation, model_config.voxel_size, self.device,
                                model_config.tsdf_max_abs_phi)
        self.cache_dir = Path(data_config.cache_dir) if data_config.cache_dir else None

    def _rotates(self, train: bool) -> bool:
        return train and (self.data_config.rotate_z or self.data_config.tilt_deg > 0)

    def _cacheable(self, train: bool) -> bool:
        d = self.data_config
        if self.cache_dir is None or (train and (d.view_dropout > 0 or d.depth_noise > 0)):
            return False
        # a TSDF under world rotation is fused in the rotated world: nothing to reuse
        return not (self.model_config.representation == "tsdf" and self._rotates(train))

    def _cache_path(self, scene: TrainScene) -> Path:
        m = self.model_config
        # "-w": TSDF features hold phi and weight (files of the phi-only layout are not read)
        name = (f"{scene.key}-v{scene.sample.num_views}-{m.representation}-{m.voxel_size * 1e3:g}mm"
                f"-phi{m.tsdf_max_abs_phi:g}-w")
        return self.cache_dir / f"{name}.npz"

    def fuse(self, scene: TrainScene, sample: MultiViewSample, train: bool) -> FusedScene:
        path = self._cache_path(scene) if self._cacheable(train) else None
        if path is not None and path.is_file():
            with np.load(path) as z:
                feats = torch.as_tensor(z["features"], device=self.device) if "features" in z else None
                return FusedScene(torch.as_tensor(z["points"], device=self.device), feats,
                                  torch.as_tensor(z["icp_points"], device=self.device))
        fused = self.fuser.fuse_sample(sample)
        if path is not None:
            import io

            buf = io.BytesIO()
            arrays = {"points": fused.points.cpu().numpy(), "icp_points": fused.icp_points.cpu().numpy()}
            if fused.point_features is not None:
                arrays["features"] = fused.point_features.cpu().numpy()
            np.savez(buf, **arrays)
            atomic_write_bytes(path, buf.getvalue(), make_parents=True)
        return fused

    def __call__(self, scenes: list[TrainScene], epoch: int = 0, train: bool = True) -> Batch:
        fused, poses, transforms = [], [], []
        for scene in scenes:
            rng = _rng(self.seed, epoch, scene.key)
            sample = augment_views(scene.sample, self.data_config, rng) if train else scene.sample
            A = world_transform(self.data_config, rng) if train else np.eye(4)
            if self.model_config.representation == "tsdf" and self._rotates(train):
                f = self.fuser.fuse_sample(move_world(sample, A))
            else:
                f = self.fuse(scene, sample, train)
                if train:
                    f = transform_fused(f, A)
            fused.append(f)
            poses.append(A @ scene.sample.poses_m2w)
            transforms.append(A)
        x = batch_scenes(fused, self.model_config)
        gt = BatchGT.from_scenes(poses, [s.classes for s in scenes], device=self.device)
        return Batch(x, gt, fused, scenes, poses, transforms)


def environment_workers(requested: int) -> int:
    """DataLoader workers: at most the CPUs this process may use."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return min(requested, cpus)
