"""`sdt6d eval` (alias `eval-bop`): score BOP-format pose estimates with the BOP24 detection AP,
or, for an MV-YCB SymMovCam folder, with the ADD(-S) family (metrics.mvycb_eval).

  sdt6d eval --dataset DIR --results CSV [--split test] [--sensor photoneo] [--exclude 18 ...]
             [--out scores.json] [--device cpu|cuda]
  sdt6d eval --dataset SYMMOVCAM --results CSV --models-dir YCB_MODELS [--split val] [--frames 50 51 52]

Reads the BOP CSV (t in mm; model -> reference camera, im_id of the reference sensor), scores it
against DIR/<split> with bop_eval.evaluate_results_csv, prints the per-object table (rows MSPD,
MSSD, MSSDmm as in the SDT-6D paper's IPD table) and writes the scores JSON (default: next to the
results, <results stem>_scores.json) through a temporary file and a rename.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (with models/ and the split)")
    parser.add_argument("--results", required=True, help="BOP CSV of estimates (scene_id,im_id,obj_id,score,R,t,time)")
    parser.add_argument("--split", default="test", help="split folder (default test)")
    parser.add_argument("--sensor", default=None,
                        help="reference sensor the estimates are in (default: the BOP toolkit's eval sensor "
                             "of a known dataset, e.g. photoneo for IPD, else the first sensor in sorted order)")
    parser.add_argument("--exclude", type=int, nargs="*", default=[], metavar="OBJ_ID",
                        help="object ids reported but left out of the means (the SDT-6D paper excludes 18 on IPD)")
    parser.add_argument("--out", default=None, help="scores JSON (default <results stem>_scores.json beside the results)")
    parser.add_argument("--models-dir", default=None,
                        help="MV-YCB only: YCB-Video's models folder (<NNN_name>/points.xyz per class)")
    parser.add_argument("--frames", type=int, nargs="+", default=[50, 51, 52],
                        help="MV-YCB only: the frames forming a sample, the first the reference (default 50 51 52)")
    parser.add_argument("--device", default=None, help="torch device for the errors (default cuda when available, else cpu)")


def run(args) -> int:
    from ..data.bop import BopFormatError
    from .bop_eval import evaluate_results_csv
    from .report import bop_table
    from .results_io import write_scores_json

    from .mvycb_eval import is_mvycb_root

    results = Path(args.results)
    out = Path(args.out) if args.out else results.with_name(f"{results.stem}_scores.json")
    if is_mvycb_root(args.dataset):
        return _run_mvycb(args, results, out)
    try:
        scores = evaluate_results_csv(args.dataset, results, split=args.split, sensor=args.sensor,
                                      exclude_obj_ids=args.exclude, device=args.device)
    except (BopFormatError, ValueError, FileNotFoundError, KeyError) as e:
        # the readers' messages name the file (and line); a traceback adds nothing for a user
        raise SystemExit(f"sdt6d eval-bop: {e}") from e
    print(bop_table(scores))
    print(f"{scores['num_images']} images of {args.dataset} [{args.split}, sensor {scores['sensor']!r}]; "
          f"{scores['num_estimates']} estimates, {scores['num_estimates_unscored']} of objects absent from their "
          f"image or of images not in the split, {scores['num_estimates_ignored']} beyond "
          f"{scores['max_estimates_per_image']} per image")
    write_scores_json(out, scores)
    print(f"wrote {out}")
    return 0


def _run_mvycb(args, results: Path, out: Path) -> int:
    from ..data.mvycb import MvYcbFormatError
    from .mvycb_eval import evaluate_mvycb_csv
    from .report import add_family_table
    from .results_io import write_scores_json

    if args.models_dir is None:
        raise SystemExit(f"sdt6d eval: {args.dataset} is an MV-YCB folder; --models-dir (YCB-Video models) is needed")
    split = "val" if args.split == "test" else args.split
    try:
        scores = evaluate_mvycb_csv(args.dataset, results, args.models_dir, split=split, frames=args.frames,
                                    device=args.device)
    except (MvYcbFormatError, ValueError, FileNotFoundError, KeyError) as e:
        raise SystemExit(f"sdt6d eval: {e}") from e
    print(add_family_table({**{str(k): v for k, v in scores["per_class"].items()}, "ALL": scores["ALL"]}))
    print(f"{scores['num_scenes']} scenes of {args.dataset} [{split}]")
    write_scores_json(out, {k: v for k, v in scores.items() if k != "records"})
    print(f"wrote {out}")
    return 0
