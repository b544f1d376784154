"""Why a ground-truth object was not found: no estimate there, one of another object, or one of
the right object in the wrong pose.

For every GT instance BOP counts (visib_fract >= 0.1) that BOP's matching at MSSD < 0.2 x
diameter left unfound (`bop_ap.GTMatch.found`), the estimates of its image (the kept 100 best)
whose model centre lies within `near` x the GT object's diameter of the GT's model centre decide:
  wrong_pose    one of them is of the GT's object (detected and classified, pose too far off)
  wrong_class   they are all of other objects (counted per object it was taken for)
  missed        there is none
Centres are the mean of the evaluation model's points, placed by each pose; poses model ->
evaluation camera, one length unit throughout (metres in this library).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from .bop_ap import VISIB_GT_MIN, GTMatch, ImageGT, keep_top_estimates_per_image
from .visibility_recall import DEFAULT_THRESHOLD, threshold_index

NEAR = 0.25  # x the GT object's diameter: an estimate this close is taken to be aimed at the GT


def failure_modes(estimates: Sequence, gt: Mapping[tuple, ImageGT], models: Mapping, matches: Sequence[GTMatch],
                  near: float = NEAR, threshold: float = DEFAULT_THRESHOLD) -> dict:
    """{obj_id: {num_gt, found, wrong_pose, wrong_class, missed, taken_for {obj_id: count}}} over
    the counted GT (see the module docstring)."""
    k = threshold_index("mssd", threshold)
    kept, _ = keep_top_estimates_per_image(estimates)
    by_image: dict = {}
    for e in kept:
        by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    centre = {o: np.asarray(m.pts, np.float64).mean(0) for o, m in models.items()}
    out: dict = {}
    for m in matches:
        if m.visib_fract < VISIB_GT_MIN:
            continue
        row = out.setdefault(m.obj_id, {"num_gt": 0, "found": 0, "wrong_pose": 0, "wrong_class": 0, "missed": 0,
                                        "taken_for": {}})
        row["num_gt"] += 1
        if m.found["mssd"][k]:
            row["found"] += 1
            continue
        g = gt[(m.scene_id, m.im_id)].instances[m.gt_index]
        c_gt = g.R @ centre[m.obj_id] + g.t
        radius = near * models[m.obj_id].diameter
        close = [e for e in by_image.get((m.scene_id, m.im_id), [])
                 if e.obj_id in centre and np.linalg.norm(e.R @ centre[e.obj_id] + e.t - c_gt) < radius]
        if any(e.obj_id == m.obj_id for e in close):
            row["wrong_pose"] += 1
        elif close:
            row["wrong_class"] += 1
            other = max(close, key=lambda e: e.score).obj_id
            row["taken_for"][other] = row["taken_for"].get(other, 0) + 1
        else:
            row["missed"] += 1
    return out
