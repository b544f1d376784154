"""Evaluation metrics with the BOP toolkit's and PoseCNN's semantics.

  pose_error   MSSD, MSPD, ADD, ADD-S: the toolkit's signatures and batched torch variants
  bop_ap       BOP24 6D-detection AP (AP_MSSD, AP_MSPD, AP_MSSD_mm; AP, AP25, AP25mm)
  adds         ADD-S / ADD(-S) AUC and < 2 cm accuracies (PoseCNN's VOC-style AUC)
  results_io   BOP CSV results and score JSON files (the one mm <-> m conversion)
  report       tables laid out as the paper's
  bop_eval     a BOP dataset (sdt6d_warp.data.bop) turned into evaluate_bop24's models and GT;
               evaluate_results_csv scores a results CSV against it (import it directly)
Symmetry transformations come from sdt6d_warp.data.symmetry (the toolkit's construction).
Lengths are in the caller's unit (metres in this library); BOP files are in millimetres.
"""
from .adds import (YCB_SYMMETRIC_CLASS_IDS, accuracy_below, add_family_scores, evaluate_add_family,  # noqa: F401
                   voc_auc)
from .bop_ap import (BOP24_ERROR_TYPES, IPD_EXCLUDED_OBJ_IDS, EvalModel, GTInstance, ImageGT,  # noqa: F401
                     coco_interpolated_ap, evaluate_bop24, greedy_match, keep_top_estimates_per_image)
from .pose_error import add, add_batch, adi, adi_batch, mspd, mspd_batch, mssd, mssd_batch  # noqa: F401
from .report import add_family_table, bop_table  # noqa: F401
from .results_io import (PoseEstimate, convert_length, read_bop_results, read_scores_json,  # noqa: F401
                         write_bop_results, write_scores_json)
