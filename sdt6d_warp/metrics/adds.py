"""The ADD(-S) family on YCB-style data: ADD-S AUC, ADD(-S) AUC, ADD-S < 2 cm, ADD(-S) < 2 cm.

These are the numbers PoseCNN introduced and PVN3D, FFB6D, MV6D and SyMFM6D report (the
SDT-6D paper's MV-YCB SymMovCam table). Conventions follow their evaluation code:

* distances in metres; ADD-S (adi) = mean over GT model points of the distance to the nearest
  point of the estimated model, ADD = mean distance of corresponding points;
  ADD(-S) = ADD-S for the symmetric classes (for YCB the 1-based ids 13, 16, 19, 20, 21:
  bowl, wood block, large clamp, extra-large clamp, foam brick) and ADD for the others;
* AUC (`voc_auc`): distances above the maximum threshold (0.1 m) become +inf and are dropped
  from the curve; the accuracy curve is cumsum(1) / n over the sorted distances (float32, as
  in their code), padded to (0, 0) and (0.1, last accuracy); the area is the VOC-style step sum
  sum (r_i - r_{i-1}) * p_i over the points where the distance changes, divided by 0.1 and
  multiplied by 100;
* "< 2 cm" (`accuracy_below`): the percentage of distances strictly below 0.02 m;
* a GT instance without an estimate counts as a failure (+inf, also for NaN distances), and
  the total n always counts every GT instance.

`evaluate_add_family` computes the distances for matched GT/estimate pairs (batched torch,
`pose_error.add_batch` / `adi_batch`) and the per-class and pooled ('ALL', as PVN3D's class 0:
every instance of every class in one list) scores.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np
import torch

from .._arrays import to_numpy
from .pose_error import DEFAULT_CHUNK_ELEMS, add_batch, adi_batch, pick_device

__all__ = ["YCB_SYMMETRIC_CLASS_IDS", "voc_auc", "accuracy_below", "add_family_scores", "InstanceDistances",
           "evaluate_add_family", "AUC_MAX_THRESHOLD_M", "ACCURACY_THRESHOLD_M"]

YCB_SYMMETRIC_CLASS_IDS = (13, 16, 19, 20, 21)
AUC_MAX_THRESHOLD_M = 0.1
ACCURACY_THRESHOLD_M = 0.02


def _distances(d: Iterable[float]) -> np.ndarray:
    D = np.array(list(d) if not isinstance(d, np.ndarray) else d, dtype=np.float64).reshape(-1)
    D[np.isnan(D)] = np.inf
    if np.any(D < 0):
        raise ValueError("distances: expected non-negative distances")
    return D


def voc_auc(distances: Iterable[float], max_threshold: float = AUC_MAX_THRESHOLD_M) -> float:
    """Area under the accuracy-threshold curve up to `max_threshold`, in percent (PoseCNN/PVN3D)."""
    D = _distances(distances)
    n = D.size
    if n == 0:
        return float("nan")
    D[D > max_threshold] = np.inf
    D = np.sort(D)
    acc = np.cumsum(np.ones((1, n)), dtype=np.float32) / n
    finite = np.isfinite(D)
    if not np.any(finite):
        return 0.0
    rec, prec = D[finite], acc[finite].astype(np.float64)
    mrec = np.concatenate(([0.0], rec, [max_threshold]))
    mpre = np.concatenate(([0.0], prec, [prec[-1]]))
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    # x (1 / 0.1) == x 10 exactly: the same floats as their '* 10 ... * 100'
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * (1.0 / max_threshold) * 100.0)


def accuracy_below(distances: Iterable[float], threshold: float = ACCURACY_THRESHOLD_M) -> float:
    """Percentage of distances strictly below `threshold` (failures as +inf count in the total)."""
    D = _distances(distances)
    if D.size == 0:
        return float("nan")
    return float(np.count_nonzero(D < threshold) / D.size * 100.0)


@dataclass
class InstanceDistances:
    """ADD and ADD-S of one GT instance (inf when it was missed)."""
    cls_id: int
    add: float
    adds: float


def add_family_scores(records: Sequence[InstanceDistances], symmetric_cls_ids: Iterable[int] = YCB_SYMMETRIC_CLASS_IDS,
                      max_threshold: float = AUC_MAX_THRESHOLD_M, accuracy_threshold: float = ACCURACY_THRESHOLD_M) -> dict:
    """Per-class and pooled ('ALL') ADD-S AUC, ADD(-S) AUC, ADD AUC and the < 2 cm accuracies."""
    sym = {int(c) for c in symmetric_cls_ids}
    by_cls: dict = {}
    for r in records:
        add_s = r.adds if int(r.cls_id) in sym else r.add
        by_cls.setdefault(int(r.cls_id), []).append((r.add, r.adds, add_s))

    def scores(rows):
        a = np.array(rows, dtype=np.float64).reshape(-1, 3)
        return {
            "ADD-S_AUC": voc_auc(a[:, 1], max_threshold),
            "ADD(-S)_AUC": voc_auc(a[:, 2], max_threshold),
            "ADD_AUC": voc_auc(a[:, 0], max_threshold),
            "ADD-S_<2cm": accuracy_below(a[:, 1], accuracy_threshold),
            "ADD(-S)_<2cm": accuracy_below(a[:, 2], accuracy_threshold),
            "count": int(a.shape[0]),
        }

    per_class = {c: scores(rows) for c, rows in sorted(by_cls.items())}
    pooled = scores([row for rows in by_cls.values() for row in rows])
    return {"per_class": per_class, "ALL": pooled, "symmetric_cls_ids": sorted(sym)}


def evaluate_add_family(pairs: Sequence[tuple], models: Mapping[int, np.ndarray], *,
                        symmetric_cls_ids: Iterable[int] = YCB_SYMMETRIC_CLASS_IDS, device=None,
                        dtype: torch.dtype = torch.float64, chunk_elems: int | None = DEFAULT_CHUNK_ELEMS) -> dict:
    """Scores of GT instances against their estimates.

    pairs: one tuple (cls_id, R_gt, t_gt, R_est, t_est) per GT instance, metres, with R_est and
        t_est None when the instance was missed (a failure).
    models: {cls_id: (n, 3) model points in metres}.
    Returns add_family_scores(...) plus 'records' (the per-instance distances). Distances are
    computed where the inputs live (CPU for numpy), or on `device` when given.
    """
    # the device follows the inputs (model points, then poses), or `device=` moves the work
    dev = pick_device(device, *models.values(), *(x for p in pairs[:1] for x in p[1:]))
    by_cls: dict = {}
    for k, p in enumerate(pairs):
        if len(p) != 5:
            raise ValueError(f"pairs[{k}]: expected (cls_id, R_gt, t_gt, R_est, t_est), got {len(p)} items")
        by_cls.setdefault(int(p[0]), []).append(k)
    add_d = np.full(len(pairs), np.inf)
    adds_d = np.full(len(pairs), np.inf)
    for cls_id, idx in by_cls.items():
        found = [k for k in idx if pairs[k][3] is not None and pairs[k][4] is not None]
        if not found:
            continue
        if cls_id not in models:
            raise KeyError(f"models: no model points for class {cls_id}")
        stack = lambda j: torch.as_tensor(np.stack([np.asarray(to_numpy(pairs[k][j]), dtype=np.float64).reshape(-1)
                                                    for k in found]), dtype=dtype, device=dev)
        Rg, tg, Re, te = stack(1).reshape(-1, 3, 3), stack(2), stack(3).reshape(-1, 3, 3), stack(4)
        pts = torch.as_tensor(models[cls_id], dtype=dtype, device=dev)
        add_d[found] = add_batch(Re, te, Rg, tg, pts, dtype=dtype, chunk_elems=chunk_elems).cpu().numpy()
        adds_d[found] = adi_batch(Re, te, Rg, tg, pts, dtype=dtype, chunk_elems=chunk_elems).cpu().numpy()
    records = [InstanceDistances(int(p[0]), float(add_d[k]), float(adds_d[k])) for k, p in enumerate(pairs)]
    out = add_family_scores(records, symmetric_cls_ids)
    out["records"] = [{"cls_id": r.cls_id, "add": r.add, "adds": r.adds} for r in records]
    return out
