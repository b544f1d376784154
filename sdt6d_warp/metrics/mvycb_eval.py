"""`sdt6d eval` on MV-YCB SymMovCam: the ADD(-S) family of a BOP-format results CSV (paper Table 3).

Estimates are model -> reference camera (the CSV's scene_id is the sequence number, im_id the
reference frame), as `sdt6d predict` writes them for such a dataset. The protocol is PoseCNN's /
SyMFM6D's: each GT instance takes the highest-scored estimate of its class in its scene (MV-YCB
holds each class once per scene), a missed instance is a failure. Model points come from
YCB-Video's models/<NNN_name>/points.xyz (data.mvycb.load_ycb_models).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .adds import evaluate_add_family
from .results_io import PoseEstimate, read_bop_results


def is_mvycb_root(root) -> bool:
    from pathlib import Path

    root = Path(root)
    return (root / "data").is_dir() and (root / "image_sets").is_dir() and (root / "dataset_config").is_dir()


def match_best_per_gt(samples: Sequence, estimates: Sequence[PoseEstimate]) -> list[tuple]:
    """(cls_id, R_gt, t_gt, R_est or None, t_est or None) per GT instance, in the reference camera."""
    by_image: dict = {}
    for e in estimates:
        by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    pairs = []
    for sample in samples:
        ref = sample.reference_view
        gt = np.asarray(sample.T_w2c[ref], np.float64) @ sample.poses_m2w
        mine = by_image.get((int(sample.scene_id), int(sample.image_ids[ref])), [])
        for g, obj_id in enumerate(sample.obj_ids):
            same = [e for e in mine if e.obj_id == int(obj_id)]
            best = max(same, key=lambda e: e.score) if same else None
            pairs.append((int(obj_id), gt[g, :3, :3], gt[g, :3, 3], None if best is None else best.R,
                          None if best is None else best.t))
    return pairs


def evaluate_mvycb_csv(root, results_csv, models_dir, split: str = "val", frames=(50, 51, 52), device=None) -> dict:
    """ADD(-S) scores (metrics.adds.add_family_scores plus 'records') of a results CSV."""
    from ..data.mvycb import MvYcbDataset, load_ycb_models

    dataset = MvYcbDataset(root, split=split, frames=frames, load_masks=False)
    samples = [dataset[i] for i in range(len(dataset))]
    pairs = match_best_per_gt(samples, read_bop_results(results_csv, unit="m"))
    scores = evaluate_add_family(pairs, load_ycb_models(root, models_dir), device=device)
    scores["num_scenes"] = len(samples)
    return scores
