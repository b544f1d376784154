"""The known objects as the network's targets and decoding see them, in metres.

`ObjectSet` holds, per class (class index c = position in `obj_ids`, logit channel c + 1):
  surface_points / surface_batch  dense surface samples of every model (the nearest-surface
                                  assignment of voxels to instances, ICP's model clouds)
  rot_points (C, P, 3)            a smaller sample of each model for the Chamfer rotation loss
  centres (C, 3)                  the model's bounding-box centre in the model frame (BOP's
                                  models_info min + size / 2): the point translation votes aim at
  diameters (C,)                  model diameters (BOP models_info), metres
  symmetries (C, S, 3, 3)         each model's symmetry rotations (BOP's set, continuous ones
                                  sampled every SYMMETRY_STEP of the diameter; identity first,
                                  padded with identities): decoding aligns the voxels' rotations
                                  of one instance to one symmetric equivalent before averaging
Built from the procedural part library, a BOP dataset's models/ (models_eval/ is only for
scoring) or point clouds (YCB-Video's points.xyz). Sampling is seeded, so the same models give the same points.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..data.pile import surface_samples


SYMMETRY_STEP = 0.05  # max_sym_disc_step of the decoding's symmetry set: 63 samples of a continuous symmetry


def symmetry_rotations(infos: Sequence[dict | None]) -> torch.Tensor:
    """(C, S, 3, 3) float32: the BOP symmetry rotations of each models_info entry (None: none)."""
    from ..data.symmetry import symmetry_transformations

    sets = [np.stack([t["R"] for t in symmetry_transformations(info, SYMMETRY_STEP)]) if info else np.eye(3)[None]
            for info in infos]
    width = max(len(r) for r in sets)
    out = np.tile(np.eye(3), (len(sets), width, 1, 1))
    for c, r in enumerate(sets):
        out[c, :len(r)] = r
    return torch.as_tensor(out, dtype=torch.float32)


@dataclass
class ObjectSet:
    obj_ids: list[int]
    surface_points: torch.Tensor  # (S, 3) float32
    surface_batch: torch.Tensor  # (S,) int32 class of each point
    rot_points: torch.Tensor  # (C, P, 3) float32
    centres: torch.Tensor  # (C, 3) float32
    diameters: torch.Tensor  # (C,) float32
    symmetries: torch.Tensor | None = None  # (C, S, 3, 3) float32; None: no symmetries

    def __post_init__(self):
        if self.symmetries is None:
            self.symmetries = torch.eye(3).expand(len(self.obj_ids), 1, 3, 3).contiguous()

    @property
    def num_classes(self) -> int:
        return len(self.obj_ids)

    def class_of(self, obj_ids) -> np.ndarray:
        """Class indices of BOP object ids; an unknown id raises, naming it."""
        lookup = {o: c for c, o in enumerate(self.obj_ids)}
        ids = np.asarray(obj_ids, dtype=np.int64).reshape(-1)
        unknown = sorted({int(o) for o in ids} - set(lookup))
        if unknown:
            raise ValueError(f"obj_ids {unknown} are not among the model's objects {self.obj_ids}")
        return np.array([lookup[int(o)] for o in ids], dtype=np.int64)

    def to(self, device) -> "ObjectSet":
        return ObjectSet(self.obj_ids, *(t.to(device) for t in (self.surface_points, self.surface_batch,
                                                                self.rot_points, self.centres, self.diameters,
                                                                self.symmetries)))

    @classmethod
    def from_meshes(cls, obj_ids: Sequence[int], meshes: Sequence[tuple], diameters: Sequence[float],
                    centres: Sequence[Sequence[float]], surface_count: int = 2048, rot_count: int = 256,
                    seed: int = 0, infos: Sequence[dict | None] | None = None) -> "ObjectSet":
        """meshes: (vertices (V, 3) metres, faces (F, 3)) per object, in obj_ids order; infos: the
        models_info entries that carry their symmetries (None: no symmetries)."""
        if len(set(int(o) for o in obj_ids)) != len(obj_ids):
            raise ValueError(f"obj_ids must be distinct, got {list(obj_ids)}")
        if not (len(meshes) == len(diameters) == len(centres) == len(obj_ids)):
            raise ValueError("obj_ids, meshes, diameters and centres must have one entry per object")
        rng = np.random.default_rng(seed)
        dense, batch, sparse = [], [], []
        for c, (v, f) in enumerate(meshes):
            dense.append(surface_samples(np.asarray(v, np.float64), np.asarray(f), surface_count, rng))
            batch.append(np.full(len(dense[-1]), c, np.int32))
            pts = surface_samples(np.asarray(v, np.float64), np.asarray(f), rot_count, rng)
            sparse.append(pts[rng.permutation(len(pts))[:rot_count]] if len(pts) >= rot_count
                          else pts[rng.integers(0, len(pts), rot_count)])
        return cls([int(o) for o in obj_ids],
                   torch.as_tensor(np.concatenate(dense), dtype=torch.float32),
                   torch.as_tensor(np.concatenate(batch)),
                   torch.as_tensor(np.stack(sparse), dtype=torch.float32),
                   torch.as_tensor(np.asarray(centres, np.float64), dtype=torch.float32),
                   torch.as_tensor(np.asarray(diameters, np.float64), dtype=torch.float32),
                   symmetry_rotations(infos if infos is not None else [None] * len(obj_ids)))

    @classmethod
    def from_point_clouds(cls, obj_ids: Sequence[int], clouds: Sequence[np.ndarray], surface_count: int = 2048,
                          rot_count: int = 256, seed: int = 0) -> "ObjectSet":
        """Models given as point clouds (metres; e.g. YCB-Video's points.xyz): subsampled (with
        repetition where a cloud is smaller), bounding-box centres, diameters as the largest
        distance between two points of the cloud's convex hull."""
        from scipy.spatial import ConvexHull

        rng = np.random.default_rng(seed)
        dense, batch, sparse, centres, diameters = [], [], [], [], []
        for c, pts in enumerate(clouds):
            pts = np.asarray(pts, np.float64).reshape(-1, 3)
            pick = lambda n: pts[rng.permutation(len(pts))[:n]] if len(pts) >= n else pts[rng.integers(0, len(pts), n)]  # noqa: E731
            dense.append(pick(surface_count))
            batch.append(np.full(len(dense[-1]), c, np.int32))
            sparse.append(pick(rot_count))
            centres.append(0.5 * (pts.min(0) + pts.max(0)))
            hull = pts[ConvexHull(pts).vertices]
            diameters.append(float(np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1)).max()))
        return cls([int(o) for o in obj_ids], torch.as_tensor(np.concatenate(dense), dtype=torch.float32),
                   torch.as_tensor(np.concatenate(batch)), torch.as_tensor(np.stack(sparse), dtype=torch.float32),
                   torch.as_tensor(np.asarray(centres), dtype=torch.float32),
                   torch.as_tensor(np.asarray(diameters), dtype=torch.float32))

    @classmethod
    def from_part_library(cls, library, surface_count: int = 2048, rot_count: int = 256) -> "ObjectSet":
        """The procedural parts (their bounding-box centre is the model origin)."""
        parts = list(library.parts)
        centres = [0.5 * (p.vertices.min(0) + p.vertices.max(0)) for p in parts]
        return cls.from_meshes([p.obj_id for p in parts], [(p.vertices, p.faces) for p in parts],
                               [p.diameter for p in parts], centres, surface_count, rot_count,
                               infos=[p.model_info() for p in parts])

    @classmethod
    def from_bop(cls, dataset, obj_ids: Sequence[int] | None = None, surface_count: int = 2048,
                 rot_count: int = 256) -> "ObjectSet":
        """The models of a BopDataset (models/, mm on disk -> metres here), all or `obj_ids`."""
        from ..data.sample import mm_to_m

        info = dataset.models_info
        ids = sorted(info) if obj_ids is None else [int(o) for o in obj_ids]
        missing = [o for o in ids if o not in info]
        if missing:
            raise ValueError(f"obj_ids {missing} have no entry in {dataset.root / 'models' / 'models_info.json'}")
        meshes = [dataset.model(o) for o in ids]
        diameters = [mm_to_m(float(info[o]["diameter"])) for o in ids]
        centres = [mm_to_m(np.array([info[o]["min_" + a] + 0.5 * info[o]["size_" + a] for a in "xyz"], np.float64))
                   for o in ids]
        return cls.from_meshes(ids, meshes, diameters, centres, surface_count, rot_count,
                               infos=[info[o] for o in ids])
