"""BOP 2024 6D-detection average precision (AP_MSSD, AP_MSPD, AP_MSSD_mm), as the BOP toolkit scores it.

This follows scripts/eval_bop24_pose.py -> eval_calc_errors.py -> eval_calc_scores.py with
eval_mode=detection, pose_matching.match_poses and score.calc_pose_detection_scores:

1. Per image, only the `max_estimates_per_image` (100) highest-scored estimates are kept, across
   all objects (inout.load_bop_results; stable sort, so ties keep file order).
2. Only images present in the ground truth (the evaluation targets) are scored, and within an
   image only estimates of objects that have a GT instance there: the toolkit computes errors
   for those (im, obj) targets alone, so an estimate of an object absent from the image is
   neither a TP nor an FP. Such estimates are counted in `num_estimates_unscored`.
3. Errors of every kept estimate against every GT instance of the same object in the image:
   MSSD with the early-out (+inf when |t_e - t_g| >= diameter), MSPD in pixels.
4. Per error type and threshold: MSSD / diameter < th (th = 0.05 .. 0.5), MSSD in mm < th
   (th = 2 .. 20), MSPD * 640 / W < th (th = 5 .. 50 px; W the width of the evaluation sensor's
   images, 2064 for IPD's photoneo). Per (image, object), estimates in decreasing score order
   are greedily matched to the not-yet-matched GT with the lowest error strictly below the
   threshold (ties: the lower GT index). Every GT takes part, whatever its visibility.
5. Per object and threshold: GT with visib_fract < 0.1 are not counted, and estimates matched
   to them are dropped (neither TP nor FP); the remaining estimates, sorted by score over all
   images, give the precision/recall curve, and AP is COCO's 101-point interpolation
   (`coco_interpolated_ap`, score.calc_ap).
6. AP of an object = mean over thresholds; AP of an error type = mean over objects that have at
   least one counted GT (objects in `exclude_obj_ids` are reported but left out of the mean).
   AP = mean(AP_MSSD, AP_MSPD) (bop24_mAP), AP25 = AP_MSSD (bop25_mAP), AP25mm = AP_MSSD_mm.

Units: poses, model points and diameters in one unit (metres in this library);
`mm_per_unit` turns MSSD into millimetres for the mm thresholds (1000 for metres, 1 for data
kept in mm, which reproduces the toolkit's arithmetic exactly). Poses are model -> evaluation
camera (the BOP cam_R_m2c / cam_t_m2c of the sensor that is scored, e.g. IPD's photoneo).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from ..data.symmetry import scale_symmetries, symmetry_transformations
from .._arrays import to_numpy
from .pose_error import DEFAULT_CHUNK_ELEMS, mspd_batch, mssd_batch, pick_device
from .results_io import PoseEstimate

__all__ = ["EvalModel", "GTInstance", "ImageGT", "GTMatch", "ErrorType", "BOP24_ERROR_TYPES", "coco_interpolated_ap",
           "keep_top_estimates_per_image", "greedy_match", "detection_ap", "evaluate_bop24",
           "IPD_EXCLUDED_OBJ_IDS", "VISIB_GT_MIN", "MAX_ESTIMATES_PER_IMAGE"]

VISIB_GT_MIN = 0.1
MAX_ESTIMATES_PER_IMAGE = 100
# the T-bracket, a 1.8 mm thin plate, left out of training and evaluation by the SDT-6D paper
IPD_EXCLUDED_OBJ_IDS = (18,)


@dataclass(frozen=True)
class ErrorType:
    """One BOP24 error setting: the raw error, its normalisation and the thresholds of correctness."""
    name: str            # key in the scores: 'mssd', 'mspd', 'mssd_mm'
    error: str           # 'mssd' or 'mspd'
    normalization: str   # 'diameter', 'image_width' (x 640 / W) or 'mm'
    thresholds: tuple


# the toolkit's threshold arrays, built the same way so that the floats are bit-identical
BOP24_ERROR_TYPES = (
    ErrorType("mssd", "mssd", "diameter", tuple(float(t) for t in np.arange(0.05, 0.51, 0.05))),
    ErrorType("mssd_mm", "mssd", "mm", tuple(float(t) for t in range(2, 21, 2))),
    ErrorType("mspd", "mspd", "image_width", tuple(float(t) for t in np.arange(5, 51, 5))),
)


@dataclass
class EvalModel:
    """An object model as the metrics need it: points (models_eval vertices when the dataset has
    them), diameter and symmetry transformations, all in one length unit. The toolkit takes the
    diameter and symmetries from the models_info.json next to the points it uses (models_eval/
    when present); the diameter both normalises MSSD and sets the early-out distance."""
    pts: np.ndarray
    diameter: float
    syms: list

    @classmethod
    def from_model_info(cls, pts: Any, model_info: Mapping[str, Any], *, scale: float = 1.0,
                        max_sym_disc_step: float = 0.01) -> "EvalModel":
        """From a models_info.json entry (lengths in its unit, mm for BOP) times `scale`
        (1e-3 for metres); `pts` must already be in the target unit."""
        if "diameter" not in model_info:
            raise ValueError("model_info: missing 'diameter'")
        syms = scale_symmetries(symmetry_transformations(model_info, max_sym_disc_step), scale)
        return cls(np.asarray(pts, dtype=np.float64), float(model_info["diameter"]) * scale, syms)

    def __post_init__(self):
        self.pts = np.asarray(self.pts, dtype=np.float64)
        if self.pts.ndim != 2 or self.pts.shape[1] != 3 or len(self.pts) == 0:
            raise ValueError(f"EvalModel.pts: expected (n, 3) points, got shape {self.pts.shape}")
        if not (self.diameter > 0):
            raise ValueError(f"EvalModel.diameter: expected a positive number, got {self.diameter}")


@dataclass
class GTInstance:
    """A ground-truth object instance in the evaluation camera (model -> camera)."""
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float

    def __post_init__(self):
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)


@dataclass
class ImageGT:
    """The ground truth of one evaluated image: its instances (in scene_gt order), the
    intrinsics of the evaluation camera and the width of its images in pixels."""
    instances: list
    K: np.ndarray
    width: int
    extra: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        if not (int(self.width) > 0):
            raise ValueError(f"ImageGT.width: expected a positive image width, got {self.width}")


# ----------------------------------------------------------------------------- building blocks

def coco_interpolated_ap(recalls: Sequence[float], precisions: Sequence[float]) -> float:
    """AP as the toolkit's score.calc_ap: the precision/recall points padded with (0, 0) and
    (1, 0), then the mean over the 101 recall levels 0, 0.01, .., 1 of the highest precision at
    a recall >= that level (COCO's interpolation)."""
    rec = np.asarray(recalls, dtype=np.float64).reshape(-1)
    pre = np.asarray(precisions, dtype=np.float64).reshape(-1)
    if rec.shape != pre.shape:
        raise ValueError(f"recalls/precisions: expected the same length, got {rec.size} and {pre.size}")
    order = np.argsort(rec, kind="stable")
    mrec = np.concatenate(([0.0], rec[order], [1.0]))
    mpre = np.concatenate(([0.0], pre[order], [0.0]))
    suffix_max = np.maximum.accumulate(mpre[::-1])[::-1]
    levels = np.linspace(0.0, 1.00, 101, endpoint=True)
    first = np.searchsorted(mrec, levels, side="left")   # first point with recall >= level
    interpolated = np.where(first < mrec.size, suffix_max[np.minimum(first, mrec.size - 1)], 0.0)
    return float(np.mean(interpolated))


def keep_top_estimates_per_image(estimates: Sequence[PoseEstimate], max_per_image: int | None = MAX_ESTIMATES_PER_IMAGE):
    """(kept, ignored_count): per (scene, image) the `max_per_image` highest-scored estimates,
    images in order of first appearance, each image's estimates sorted by decreasing score
    (stable), as inout.load_bop_results."""
    if max_per_image is None:
        return list(estimates), 0
    groups: dict = {}
    for e in estimates:
        groups.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    kept, ignored = [], 0
    for ests in groups.values():
        ests = sorted(ests, key=lambda e: e.score, reverse=True)
        ignored += max(0, len(ests) - max_per_image)
        kept.extend(ests[:max_per_image])
    return kept, ignored


def greedy_match(errors: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Greedy matching of one (image, object) for several thresholds at once.

    errors: (E, G) errors of E estimates, already in decreasing score order, against G GT.
    Returns (T, E) int: the matched GT index per threshold, or -1. Each estimate takes the
    not-yet-matched GT with the lowest error strictly below the threshold (the lower index on
    ties), as pose_matching.match_poses.
    """
    err = np.asarray(errors, dtype=np.float64)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if err.ndim != 2:
        raise ValueError(f"errors: expected an (E, G) matrix, got shape {err.shape}")
    E, G = err.shape
    T = th.size
    out = np.full((T, E), -1, dtype=np.int64)
    if E == 0 or G == 0:
        return out
    matched = np.zeros((T, G), dtype=bool)
    rows = np.arange(T)
    for e in range(E):
        cand = (err[e][None, :] < th[:, None]) & ~matched
        best = np.where(cand, err[e][None, :], np.inf).argmin(axis=1)
        ok = cand[rows, best]
        out[ok, e] = best[ok]
        matched[rows[ok], best[ok]] = True
    return out


def detection_ap(scores: np.ndarray, status: np.ndarray, num_gt: int) -> float:
    """AP of one object at one threshold from its estimates (over all images).

    scores: (E,) in the toolkit's estimate order (ties in score keep this order);
    status: (E,) 1 = TP (matched to a counted GT), 0 = FP (unmatched), -1 = dropped (matched to
    a GT below the visibility limit); num_gt: the number of counted GT.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    status = np.asarray(status).reshape(-1)
    keep = status >= 0
    s, st = scores[keep], status[keep]
    order = np.argsort(-s, kind="stable")
    tp = np.cumsum(st[order] == 1)
    fp = np.cumsum(st[order] == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        recalls = tp / float(num_gt)
        precisions = tp / (tp + fp)
    precisions[~np.isfinite(precisions)] = 0.0
    return coco_interpolated_ap(recalls, precisions)


# ----------------------------------------------------------------------------- the evaluator

@dataclass
class _Group:
    """The estimates of one object in one image against that image's GT of the object."""
    key: tuple
    obj_id: int
    gt_index: np.ndarray       # the GT's positions in its image's instances
    est_index: np.ndarray      # indices into the kept estimate list, decreasing score
    scores: np.ndarray
    gt_visib: np.ndarray
    width: int
    mssd: np.ndarray = None    # (E, G)
    mspd: np.ndarray = None


def _inputs_device(device, estimates, gt, models) -> torch.device:
    """`device`, else where the inputs are: the first torch tensor among the model points, the
    first estimate's pose and the first GT instance's pose; else the CPU."""
    first_gt = next(iter(gt.values()), None)
    gt_pose = (first_gt.instances[0].R, first_gt.instances[0].t) if first_gt is not None and first_gt.instances else ()
    est_pose = (estimates[0].R, estimates[0].t) if estimates else ()
    return pick_device(device, *(m.pts for m in models.values()), *est_pose, *gt_pose)


def _normalized(group: _Group, et: ErrorType, model: EvalModel, mm_per_unit: float) -> np.ndarray:
    raw = group.mssd if et.error == "mssd" else group.mspd
    if et.normalization == "diameter":
        return raw / model.diameter
    if et.normalization == "mm":
        return raw if mm_per_unit == 1.0 else raw * mm_per_unit
    if et.normalization == "image_width":
        return (640.0 / group.width) * raw
    raise ValueError(f"unknown normalization {et.normalization!r}")


def evaluate_bop24(estimates: Iterable[PoseEstimate], gt: Mapping[tuple, ImageGT], models: Mapping[int, EvalModel], *,
                   mm_per_unit: float = 1000.0, exclude_obj_ids: Iterable[int] = (),
                   max_estimates_per_image: int | None = MAX_ESTIMATES_PER_IMAGE, visib_gt_min: float = VISIB_GT_MIN,
                   error_types: Sequence[ErrorType] = BOP24_ERROR_TYPES, device=None,
                   dtype: torch.dtype = torch.float64, chunk_elems: int | None = DEFAULT_CHUNK_ELEMS,
                   gt_matches: bool = False) -> dict:
    """BOP24 detection scores of `estimates` against `gt` ({(scene_id, im_id): ImageGT}).

    `gt` order is the toolkit's target order (it only decides ties in score between images).
    Returns a dict: AP, AP25, AP25mm, AP_MSSD, AP_MSPD, AP_MSSD_mm, the toolkit's names
    (bop24_mAP, bop24_mAP_mssd, bop24_mAP_mspd, bop24_mAP_mssd_mm, bop25_mAP, bop25_mAP_mm),
    per_object {obj_id: {AP_MSSD, AP_MSPD, AP_MSSD_mm, num_gt, excluded}}, per_threshold
    {error name: {'thresholds': [...], 'ap': {obj_id: [...]}}}, counts and the average time per
    image (-1 when some estimate has none). A mean over no object is nan. The errors are computed
    where the inputs live (CPU for numpy; the device of torch model points or poses), or on
    `device` when given.

    gt_matches: also return, under "gt_matches", one GTMatch per GT instance (sorted by scene,
    image and the GT's index in the image):
    whether an estimate was matched to it at each threshold of each error type, whatever its
    visibility (recall against visibility is drawn from these).
    """
    estimates = list(estimates)
    excluded = {int(o) for o in exclude_obj_ids}
    dev = _inputs_device(device, estimates, gt, models)
    kept, ignored = keep_top_estimates_per_image(estimates, max_estimates_per_image)

    # average run time per image, as eval_bop24_pose.py (all estimates must carry a time)
    times: dict = {}
    times_available = len(kept) > 0
    for e in kept:
        if e.time < 0:
            times_available = False
            break
        key = (int(e.scene_id), int(e.im_id))
        if key in times and abs(times[key] - e.time) > 0.001:
            raise ValueError(f"estimates: the run time of scene {key[0]} image {key[1]} differs between its estimates")
        times.setdefault(key, e.time)
    average_time = float(np.mean(list(times.values()))) if times_available else -1.0

    by_im_obj: dict = {}
    for i, e in enumerate(kept):
        by_im_obj.setdefault((int(e.scene_id), int(e.im_id)), {}).setdefault(int(e.obj_id), []).append(i)

    # groups in the toolkit's order: target images, objects by first appearance in the image's GT
    groups: list[_Group] = []
    num_gt: dict = {}
    pairs: dict = {}      # obj_id -> lists of pose pairs for the batched error computation
    scored = 0
    for key, image in gt.items():
        if not isinstance(image, ImageGT):
            raise TypeError(f"gt[{key}]: expected an ImageGT, got {type(image).__name__}")
        im_objs = by_im_obj.get((int(key[0]), int(key[1])), {})
        obj_order = []
        for inst in image.instances:
            if inst.obj_id not in obj_order:
                obj_order.append(int(inst.obj_id))
        for obj_id in obj_order:
            if obj_id not in models:
                raise KeyError(f"models: no EvalModel for object {obj_id} (in the ground truth of scene {key[0]} image {key[1]})")
            gts = [g for g in image.instances if int(g.obj_id) == obj_id]
            visib = np.array([float(g.visib_fract) for g in gts])
            num_gt[obj_id] = num_gt.get(obj_id, 0) + int(np.sum(visib >= visib_gt_min))
            idx = np.array(im_objs.get(obj_id, []), dtype=np.int64)
            scored += idx.size
            gt_index = np.array([k for k, g in enumerate(image.instances) if int(g.obj_id) == obj_id], dtype=np.int64)
            grp = _Group(key, obj_id, gt_index, idx, np.array([kept[i].score for i in idx], dtype=np.float64), visib,
                         int(image.width))
            groups.append(grp)
            if idx.size:
                p = pairs.setdefault(obj_id, {"Re": [], "te": [], "Rg": [], "tg": [], "K": [], "slots": []})
                for a, i in enumerate(idx):
                    for b, g in enumerate(gts):
                        p["Re"].append(kept[i].R), p["te"].append(kept[i].t)
                        p["Rg"].append(g.R), p["tg"].append(g.t), p["K"].append(image.K)
                        p["slots"].append((len(groups) - 1, a, b))

    # errors, batched per object (one model, one symmetry set)
    need = {et.error for et in error_types}
    for grp in groups:
        E, G = grp.est_index.size, grp.gt_visib.size
        grp.mssd = np.full((E, G), np.inf)
        grp.mspd = np.full((E, G), np.inf)
    for obj_id, p in pairs.items():
        m = models[obj_id]
        Re, te, Rg, tg, K = (torch.as_tensor(np.stack([to_numpy(x) for x in p[k]]), dtype=dtype, device=dev)
                             for k in ("Re", "te", "Rg", "tg", "K"))
        pts = torch.as_tensor(m.pts, dtype=dtype, device=dev)
        res = {}
        if "mssd" in need:
            res["mssd"] = mssd_batch(Re, te, Rg, tg, pts, m.syms, early_out_diameter=m.diameter,
                                     dtype=dtype, chunk_elems=chunk_elems).cpu().numpy()
        if "mspd" in need:
            res["mspd"] = mspd_batch(Re, te, Rg, tg, K, pts, m.syms, dtype=dtype, chunk_elems=chunk_elems).cpu().numpy()
        for k, (gi, a, b) in enumerate(p["slots"]):
            for name, vals in res.items():
                getattr(groups[gi], name)[a, b] = vals[k]

    # matching and AP per error type, object and threshold
    objects = sorted(num_gt)
    per_threshold: dict = {}
    found: dict = {}  # (group index, error name) -> (T, G) bool: GT matched at each threshold
    for et in error_types:
        th = np.asarray(et.thresholds, dtype=np.float64)
        obj_scores = {o: [] for o in objects}
        obj_status = {o: [] for o in objects}
        for gi, grp in enumerate(groups):
            if grp.est_index.size == 0:
                continue
            match = greedy_match(_normalized(grp, et, models[grp.obj_id], mm_per_unit), th)     # (T, E)
            if gt_matches:
                found[gi, et.name] = (match[:, :, None] == np.arange(grp.gt_visib.size)[None, None, :]).any(axis=1)
            visible = grp.gt_visib >= visib_gt_min
            status = np.where(match < 0, 0, np.where(visible[np.maximum(match, 0)], 1, -1))
            obj_scores[grp.obj_id].append(grp.scores)
            obj_status[grp.obj_id].append(status)
        aps = {}
        for o in objects:
            s = np.concatenate(obj_scores[o]) if obj_scores[o] else np.zeros(0)
            st = np.concatenate(obj_status[o], axis=1) if obj_status[o] else np.zeros((th.size, 0), dtype=np.int64)
            if num_gt[o] == 0:
                aps[o] = [float("nan")] * th.size   # no counted GT: the object is left out
            else:
                aps[o] = [detection_ap(s, st[k], num_gt[o]) for k in range(th.size)]
        per_threshold[et.name] = {"thresholds": list(et.thresholds), "ap": aps}

    per_object = {}
    for o in objects:
        row = {"num_gt": int(num_gt[o]), "excluded": o in excluded}
        for et in error_types:
            row[_ap_key(et.name)] = float(np.mean(per_threshold[et.name]["ap"][o])) if num_gt[o] > 0 else float("nan")
        per_object[o] = row
    counted = [o for o in objects if num_gt[o] > 0 and o not in excluded]

    def mean_over_objects(name):
        vals = [per_object[o][_ap_key(name)] for o in counted]
        return float(np.mean(vals)) if vals else float("nan")

    out = {_ap_key(et.name): mean_over_objects(et.name) for et in error_types}
    if "AP_MSSD" in out and "AP_MSPD" in out:
        out["AP"] = float(np.mean([out["AP_MSSD"], out["AP_MSPD"]]))
        out["bop24_mAP"] = out["AP"]
    if "AP_MSSD" in out:
        out["AP25"] = out["bop25_mAP"] = out["bop24_mAP_mssd"] = out["AP_MSSD"]
    if "AP_MSPD" in out:
        out["bop24_mAP_mspd"] = out["AP_MSPD"]
    if "AP_MSSD_mm" in out:
        out["AP25mm"] = out["bop25_mAP_mm"] = out["bop24_mAP_mssd_mm"] = out["AP_MSSD_mm"]
    out.update({
        "per_object": per_object,
        "per_threshold": per_threshold,
        "objects_scored": counted,
        "excluded_obj_ids": sorted(excluded),
        "num_estimates": len(estimates),
        "num_estimates_ignored": int(ignored),
        "num_estimates_unscored": int(len(kept) - scored),
        "average_time_per_image": average_time,
        "visib_gt_min": float(visib_gt_min),
        "max_estimates_per_image": max_estimates_per_image,
    })
    if gt_matches:
        out["gt_matches"] = _gt_matches(groups, found, error_types)
    return out


@dataclass
class GTMatch:
    """One GT instance of an image and whether an estimate was matched to it: found[error name]
    is (T,) bool over that error type's thresholds."""
    scene_id: int
    im_id: int
    gt_index: int
    obj_id: int
    visib_fract: float
    found: dict


def _gt_matches(groups: list, found: dict, error_types: Sequence[ErrorType]) -> list:
    out = []
    for gi, grp in enumerate(groups):
        for b, k in enumerate(grp.gt_index):
            hits = {et.name: (found[gi, et.name][:, b] if (gi, et.name) in found
                              else np.zeros(len(et.thresholds), dtype=bool)) for et in error_types}
            out.append(GTMatch(int(grp.key[0]), int(grp.key[1]), int(k), grp.obj_id, float(grp.gt_visib[b]), hits))
    out.sort(key=lambda m: (m.scene_id, m.im_id, m.gt_index))
    return out


def _ap_key(name: str) -> str:
    return {"mssd": "AP_MSSD", "mspd": "AP_MSPD", "mssd_mm": "AP_MSSD_mm"}.get(name, "AP_" + name)
