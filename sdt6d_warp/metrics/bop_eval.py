"""Scoring BOP-format pose estimates against a BOP dataset: the bridge from `data.bop.BopDataset`
to `bop_ap.evaluate_bop24`.

  eval_models(dataset, obj_ids)   {obj_id: EvalModel} from models_eval/ (else models/) and the
                                  models_info.json beside the points used, as the toolkit does
  image_gts(dataset)              {(scene_id, im_id): ImageGT} of the reference camera of every
                                  image group, in the dataset's order (the toolkit's target order)
  bop24_inputs(dataset)           both of the above, for the objects in the ground truth
  unknown_estimates(est, gt, ids) the rows naming scenes, images or objects the dataset lacks
  evaluate_results_csv(root, csv) read a BOP CSV and return evaluate_bop24's scores dict; rows
                                  the dataset lacks raise UnknownEstimates (or are skipped, as
                                  the BOP toolkit does, with ignore_unknown=True)

Estimates are scored in the reference camera of each group (BopDataset.reference_sensor, by
default the BOP toolkit's eval sensor, e.g. IPD's photoneo), so `im_id` in the CSV is the
reference sensor's image id, and R, t are model -> reference camera (BOP cam_R_m2c / cam_t_m2c).

Units: the loader returns metres and the CSV reader converts the files' millimetres to metres
(results_io.convert_length); models_info lengths are scaled with data.sample.mm_to_m. Everything
passed to evaluate_bop24 is in metres, with mm_per_unit from the same conversion helpers.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Optional, Sequence

from ..data.bop import BopDataset, BopFormatError, load_json
from ..data.sample import mm_to_m
from .bop_ap import EvalModel, GTInstance, ImageGT, evaluate_bop24
from .results_io import convert_length, read_bop_results

__all__ = ["eval_models_info", "eval_models", "image_gts", "bop24_inputs", "unknown_estimates", "UnknownEstimates",
           "evaluate_results_csv"]

# the factors evaluate_bop24 needs, taken from the one conversion at the BOP boundary
_M_PER_MM = float(mm_to_m(1.0))
_MM_PER_M = convert_length(1.0, "m", "mm")


def eval_models_info(dataset: BopDataset) -> tuple[dict, Path]:
    """({obj_id: models_info entry (mm)}, its path): models_eval/models_info.json when the dataset
    has models_eval/, else models/models_info.json (the points and the diameter must agree)."""
    path = dataset.root / "models_eval" / "models_info.json"
    if (dataset.root / "models_eval").is_dir():
        raw = load_json(path)
        if not isinstance(raw, dict):
            raise BopFormatError(f"{path}: expected an object keyed by obj_id")
        return {int(k): v for k, v in raw.items()}, path
    return dataset.models_info, dataset.root / "models" / "models_info.json"


def eval_models(dataset: BopDataset, obj_ids: Iterable[int], max_sym_disc_step: float = 0.01) -> dict:
    """{obj_id: EvalModel} in metres: the vertices of models_eval/ (models/ when absent) with the
    diameter and symmetries of the models_info.json beside them."""
    info, info_path = eval_models_info(dataset)
    models = {}
    for obj_id in sorted({int(o) for o in obj_ids}):
        if obj_id not in info:
            raise BopFormatError(f"{info_path}: no entry for obj_id {obj_id}")
        pts_m, _faces = dataset.model(obj_id, eval_model=True)
        try:
            models[obj_id] = EvalModel.from_model_info(pts_m, info[obj_id], scale=_M_PER_MM,
                                                       max_sym_disc_step=max_sym_disc_step)
        except ValueError as e:
            raise BopFormatError(f"{info_path}: obj_id {obj_id}: {e}") from None
    return models


def image_gts(dataset: BopDataset) -> dict:
    """{(scene_id, im_id): ImageGT} of each group's reference view, in the dataset's order.

    Instances keep the reference view's scene_gt order with its visib_fract; K and the image
    width are the reference camera's. A reference image shared by two groups is listed once.
    """
    out: dict = {}
    for n in range(len(dataset)):
        sample = dataset[n]
        ref = sample.reference_view
        key = (int(sample.scene_id), int(sample.image_ids[ref]))
        if key in out:
            continue
        poses = sample.poses_m2c(ref)
        instances = []
        for i in range(sample.num_objects):
            visib = float(sample.visib_fract[i, ref])
            if visib != visib:  # NaN: the dataset has no scene_gt_info for this image
                raise BopFormatError(f"{dataset.split_dir / f'{key[0]:06d}'}: no visib_fract for GT {i} of image {key[1]} "
                                     f"(sensor {sample.sensors[ref]!r}); scene_gt_info is needed to score")
            instances.append(GTInstance(int(sample.obj_ids[i]), poses[i, :3, :3], poses[i, :3, 3], visib))
        width = sample.image_sizes[ref][0]
        out[key] = ImageGT(instances, sample.Ks[ref], width, extra={"sensor": sample.sensors[ref]})
    return out


def bop24_inputs(dataset: BopDataset, max_sym_disc_step: float = 0.01) -> tuple[dict, dict]:
    """(models, gt) for evaluate_bop24: EvalModels of every object in the ground truth, ImageGTs."""
    gt = image_gts(dataset)
    obj_ids = {g.obj_id for image in gt.values() for g in image.instances}
    return eval_models(dataset, obj_ids, max_sym_disc_step), gt


class UnknownEstimates(ValueError):
    """Rows of a results file that name scenes, images or objects the dataset does not have (a
    results file of another dataset or split scores 0 without a word otherwise)."""


def unknown_estimates(estimates: Sequence, gt: dict, obj_ids: Iterable[int]) -> list[tuple[int, str]]:
    """(row index, what the dataset lacks) of every estimate whose scene, reference image (the
    keys of `gt`) or object (`obj_ids`, the dataset's models) is not in the dataset."""
    scenes = {s for s, _ in gt}
    known_objects = {int(o) for o in obj_ids}
    out = []
    for k, e in enumerate(estimates):
        if e.scene_id not in scenes:
            out.append((k, f"scene {e.scene_id}"))
        elif (e.scene_id, e.im_id) not in gt:
            out.append((k, f"image {e.im_id} of scene {e.scene_id}"))
        elif e.obj_id not in known_objects:
            out.append((k, f"object {e.obj_id}"))
    return out


def describe_unknown(unknown: list[tuple[int, str]], total: int, results, split_dir, shown: int = 3) -> str:
    """One line naming the first `shown` unknown rows (1-based rows of estimates)."""
    first = ", ".join(f"row {k + 1} ({what})" for k, what in unknown[:shown])
    more = f" and {len(unknown) - shown} more" if len(unknown) > shown else ""
    return f"{results}: {len(unknown)} of {total} rows name what {split_dir} does not have: {first}{more}"


def open_for_scoring(dataset_root, split: str = "test", sensor: Optional[str] = None,
                     scene_ids: Optional[Sequence[int]] = None) -> BopDataset:
    """A BopDataset that reads only the reference sensor's files (depth for the image width, no
    masks). `sensor` None: the loader's default reference (BopDataset.default_reference: the BOP
    toolkit's eval sensor of a known dataset, else the first sensor sorted), which must then be
    the same in every scene."""
    if sensor is None:
        probe = BopDataset(dataset_root, split=split, load_masks=False, scene_ids=scene_ids)
        refs = {sid: probe.default_reference(probe.scene_sensors(sid)) for sid in probe.scene_dirs}
        if len(set(refs.values())) != 1:
            raise BopFormatError(f"{probe.split_dir}: scenes have different default reference sensors "
                                 f"{sorted(set(refs.values()))}; name the reference sensor")
        sensor = next(iter(refs.values()))
    return BopDataset(dataset_root, split=split, sensors=[sensor], reference_sensor=sensor, load_masks=False,
                      scene_ids=scene_ids)


def evaluate_results_csv(dataset_root: str | os.PathLike, results_csv: str | os.PathLike, split: str = "test",
                         sensor: Optional[str] = None, exclude_obj_ids: Iterable[int] = (),
                         scene_ids: Optional[Sequence[int]] = None, device=None, ignore_unknown: bool = False,
                         **evaluate_kwargs) -> dict:
    """BOP24 scores (evaluate_bop24's dict) of a BOP CSV of estimates in the reference camera.

    sensor: the reference sensor scored (default as open_for_scoring); exclude_obj_ids:
    objects reported but left out of the means (18 for IPD in the SDT-6D paper); rows naming
    scenes, images or objects the dataset lacks raise UnknownEstimates unless `ignore_unknown`
    (then they are skipped and counted in num_estimates_unknown); further keyword arguments go to
    evaluate_bop24. The dict also names the dataset, split, sensor and results, and lists the
    scored objects no estimate names (objects_without_estimates: they score 0).
    """
    estimates = read_bop_results(results_csv, unit="m")
    dataset = open_for_scoring(dataset_root, split, sensor, scene_ids)
    models, gt = bop24_inputs(dataset)
    unknown = unknown_estimates(estimates, gt, eval_models_info(dataset)[0])
    if unknown and not ignore_unknown:
        raise UnknownEstimates(describe_unknown(unknown, len(estimates), results_csv, dataset.split_dir))
    skipped = {k for k, _ in unknown}
    estimates = [e for k, e in enumerate(estimates) if k not in skipped]
    scores = evaluate_bop24(estimates, gt, models, mm_per_unit=_MM_PER_M, exclude_obj_ids=exclude_obj_ids,
                            device=device, **evaluate_kwargs)
    named = {e.obj_id for e in estimates}
    scores.update({"dataset": str(dataset_root), "split": split, "sensor": dataset.reference_sensor,
                   "results": str(results_csv), "num_images": len(gt), "num_estimates_unknown": len(unknown),
                   "objects_without_estimates": sorted(o for o in models if o not in named)})
    return scores
