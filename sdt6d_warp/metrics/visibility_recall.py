"""Recall against visible fraction: how detection degrades as parts hide under others.

From the per-GT matches of `bop_ap.evaluate_bop24(..., gt_matches=True)` (BOP's own greedy
matching, so a GT counts as found exactly when BOP's matching at that threshold gives it an
estimate): the GT instances are binned by their visib_fract in the evaluated (reference) view,
in bins of `bin_width` from 0 to 1 (the last bin holds 1.0), and each bin's recall is the share
of its GT found at MSSD < threshold x diameter. Every GT takes part here, also those under BOP's
10 % visibility limit (AP leaves them out), so the first bin shows what the other views add.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .bop_ap import BOP24_ERROR_TYPES, GTMatch

DEFAULT_THRESHOLD = 0.2  # MSSD / diameter, the middle of BOP's 0.05 .. 0.5


def threshold_index(error: str, threshold: float) -> int:
    """The position of `threshold` among the BOP24 thresholds of `error` ('mssd', 'mspd', 'mssd_mm')."""
    for et in BOP24_ERROR_TYPES:
        if et.name == error:
            hits = [k for k, t in enumerate(et.thresholds) if abs(t - threshold) < 1e-9]
            if not hits:
                raise ValueError(f"threshold {threshold} is not one of BOP's {error} thresholds {list(et.thresholds)}")
            return hits[0]
    raise ValueError(f"error must be one of {[et.name for et in BOP24_ERROR_TYPES]}, got {error!r}")


def recall_by_visibility(matches: Sequence[GTMatch], error: str = "mssd", threshold: float = DEFAULT_THRESHOLD,
                         bin_width: float = 0.1) -> dict:
    """{error, threshold, bin_edges (B+1,), num_gt (B,), found (B,), recall (B,; None where a bin
    is empty)} of GT matches, binned by visible fraction."""
    if not 0 < bin_width <= 1:
        raise ValueError(f"bin_width must be in (0, 1], got {bin_width}")
    k = threshold_index(error, threshold)
    bins = int(round(1.0 / bin_width))
    edges = np.linspace(0.0, 1.0, bins + 1)
    visib = np.array([m.visib_fract for m in matches], dtype=np.float64)
    hit = np.array([bool(m.found[error][k]) for m in matches], dtype=bool)
    which = np.clip(np.floor(visib / bin_width + 1e-9).astype(np.int64), 0, bins - 1)
    num = np.bincount(which, minlength=bins)
    found = np.bincount(which, weights=hit, minlength=bins).astype(np.int64)
    recall = [float(f / n) if n else None for f, n in zip(found, num)]
    return {"error": error, "threshold": float(threshold), "bin_edges": [float(e) for e in edges],
            "num_gt": num.tolist(), "found": found.tolist(), "recall": recall}
