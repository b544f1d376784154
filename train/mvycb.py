"""MV-YCB SymMovCam as a training source, and its ADD(-S) evaluation (paper Table 3).

Scenes come from sdt6d_warp.data.mvycb.MvYcbDataset (one sequence = one multi-view sample of the
configured frames, e.g. three views for mvycb-2mm.yaml). The object models are YCB-Video's point
clouds, ROOT_MODELS/<NNN_name>/points.xyz (x y z in metres per line), named by the lines of the
dataset's dataset_config/classes_with_numbers.txt; obj_id = 1-based line number, as the reader
numbers classes. Symmetric classes follow the YCB habit (13, 16, 19, 20, 21).

Evaluation follows PoseCNN / SyMFM6D: each GT instance takes the highest-scored estimate of its
class in that scene (each class appears once per MV-YCB scene), a missed instance is a failure,
and the ADD-S AUC, ADD(-S) AUC and < 2 cm accuracies come from metrics.adds.
"""
from __future__ import annotations

from sdt6d_warp.data.mvycb import MvYcbDataset, load_ycb_models
from sdt6d_warp.metrics.adds import evaluate_add_family
from sdt6d_warp.metrics.mvycb_eval import match_best_per_gt
from sdt6d_warp.model.objects import ObjectSet

from .config import DataConfig
from .data import ReaderScenes


load_models = load_ycb_models  # {obj_id: points} of the YCB-Video models


def objects_from_models(models: dict, obj_ids=None, surface_count: int = 2048, rot_count: int = 256) -> ObjectSet:
    ids = sorted(models) if obj_ids is None else [int(o) for o in obj_ids]
    missing = [o for o in ids if o not in models]
    if missing:
        raise ValueError(f"obj_ids {missing} have no model points")
    return ObjectSet.from_point_clouds(ids, [models[o] for o in ids], surface_count, rot_count)


class MvYcbScenes(ReaderScenes):
    """The sequences of one MV-YCB split as TrainScenes."""

    source = "mvycb"

    def __init__(self, config: DataConfig, split: str, objects: ObjectSet):
        super().__init__(MvYcbDataset(config.root, split=split, frames=config.frames), split, objects)

    def key(self, sample) -> str:
        return f"mvycb-{self.split}-{sample.scene_id}"


def add_family_of_detections(samples, detections, models: dict) -> dict:
    """ADD(-S) scores (metrics.adds) of per-scene detections {obj_ids, scores, poses model->world}
    against the samples' GT, in each sample's reference camera."""
    from sdt6d_warp.metrics.sample_eval import detections_to_estimates

    pairs = match_best_per_gt(samples, detections_to_estimates(samples, detections))
    return evaluate_add_family(pairs, models)
