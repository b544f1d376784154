"""BOP24 scoring of in-memory samples: the bridge between the network's detections and bop_ap.

Training validates on generated scenes that never touch the disk, so the ground truth comes from
`MultiViewSample`s (the reference view's frame, its intrinsics and image width, per-GT visib_fract
of that view) and the models from an `ObjectSet`-like source of vertices, diameters and BOP
symmetries. `detections_to_estimates` turns model->world detections into PoseEstimates in the
reference camera, the frame BOP scores in (as bop_eval does for files on disk).
"""
from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

from ..data.symmetry import scale_symmetries, symmetry_transformations
from .bop_ap import EvalModel, GTInstance, ImageGT
from .results_io import PoseEstimate


def image_gt_of_sample(sample) -> tuple[tuple[int, int], ImageGT]:
    """((scene_id, im_id of the reference view), ImageGT) of one MultiViewSample."""
    ref = sample.reference_view
    poses = sample.poses_m2c(ref)
    key = (int(sample.scene_id), int(sample.image_ids[ref]))
    visib = np.asarray(sample.visib_fract[:, ref], np.float64)
    if np.isnan(visib).any():  # BOP AP ignores GT under 10 % visible: it cannot be guessed
        raise ValueError(f"scene {key[0]} image {key[1]}: no visib_fract for GT "
                         f"{np.flatnonzero(np.isnan(visib)).tolist()} in the reference view; BOP scoring needs it")
    instances = [GTInstance(int(sample.obj_ids[i]), poses[i, :3, :3], poses[i, :3, 3], float(visib[i]))
                 for i in range(sample.num_objects)]
    return key, ImageGT(instances, sample.Ks[ref], sample.image_sizes[ref][0])


def eval_models_of_parts(parts: Iterable, max_sym_disc_step: float = 0.01) -> dict:
    """{obj_id: EvalModel} in metres from procedural Parts (data.parts.Part)."""
    out = {}
    for p in parts:
        info = p.model_info()  # mm
        syms = scale_symmetries(symmetry_transformations(info, max_sym_disc_step), 1e-3)
        out[int(p.obj_id)] = EvalModel(p.vertices, p.diameter, syms)
    return out


def detections_to_estimates(samples: Sequence, scene_detections: Sequence[Mapping], times: Sequence[float] | None = None
                            ) -> list[PoseEstimate]:
    """PoseEstimates in each sample's reference camera. scene_detections[i]: {'obj_ids' (L,),
    'scores' (L,), 'poses' (L, 4, 4) model->world} for samples[i]; times[i]: seconds per scene."""
    out = []
    for i, (sample, det) in enumerate(zip(samples, scene_detections)):
        ref = sample.reference_view
        T = np.asarray(sample.T_w2c[ref], np.float64) @ np.asarray(det["poses"], np.float64).reshape(-1, 4, 4)
        im_id = int(sample.image_ids[ref])
        t = -1.0 if times is None else float(times[i])
        for obj_id, score, pose in zip(np.asarray(det["obj_ids"]).reshape(-1), np.asarray(det["scores"]).reshape(-1), T):
            out.append(PoseEstimate(int(sample.scene_id), im_id, int(obj_id), float(score), pose[:3, :3], pose[:3, 3], t))
    return out
