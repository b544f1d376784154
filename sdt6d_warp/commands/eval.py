"""`sdt6d eval` (alias `eval-bop`): score BOP-format pose estimates with the BOP24 detection AP,
or, for an MV-YCB SymMovCam folder, with the ADD(-S) family (metrics.mvycb_eval).

  sdt6d eval --dataset DIR --results CSV [--split test] [--sensor photoneo] [--exclude 18 ...]
             [--out scores.json] [--overwrite] [--ignore-unknown] [--device cpu|cuda]
  sdt6d eval --dataset SYMMOVCAM --results CSV --models-dir YCB_MODELS [--split val] [--frames 50 51 52]

Reads the BOP CSV (t in mm; model -> reference camera, im_id of the reference sensor), scores it
against DIR/<split> with bop_eval.evaluate_results_csv, prints the per-object table (rows MSPD,
MSSD, MSSDmm as in the SDT-6D paper's IPD table) and writes the scores JSON (default: next to the
results, <results stem>_scores.json; an existing one needs --overwrite) atomically.

Rows naming scenes, images or objects the dataset does not have (a results file of another
dataset or split) are refused, the first few named; --ignore-unknown skips them as the BOP
toolkit does. The dataset's objects that no estimate names are listed: they score 0.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="BOP dataset folder (with models/ and the split)")
    parser.add_argument("--results", required=True, type=Path,
                        help="BOP CSV of estimates (scene_id,im_id,obj_id,score,R,t,time)")
    parser.add_argument("--split", default="test", help="split folder (default test)")
    parser.add_argument("--sensor", default=None,
                        help="reference sensor the estimates are in (default: the BOP toolkit's eval sensor "
                             "of a known dataset, e.g. photoneo for IPD, else the first sensor in sorted order)")
    parser.add_argument("--exclude", type=int, nargs="*", default=[], metavar="OBJ_ID",
                        help="object ids reported but left out of the means (the SDT-6D paper excludes 18 on IPD)")
    parser.add_argument("--out", type=Path, default=None,
                        help="scores JSON (default <results stem>_scores.json beside the results)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--ignore-unknown", action="store_true",
                        help="skip rows of scenes, images or objects the dataset lacks (as the BOP toolkit does)")
    parser.add_argument("--models-dir", type=Path, default=None,
                        help="MV-YCB only: YCB-Video's models folder (<NNN_name>/points.xyz per class)")
    parser.add_argument("--frames", type=int, nargs="+", default=[50, 51, 52],
                        help="MV-YCB only: the frames forming a sample, the first the reference (default 50 51 52)")
    parser.add_argument("--device", default=None, help="torch device for the errors (default cuda when available, else cpu)")


def run(args: argparse.Namespace) -> int:
    from sdt6d_warp.metrics.mvycb_eval import is_mvycb_root

    checks.existing_folder(args.dataset, "--dataset")
    results = checks.existing_file(args.results, "--results")
    out = args.out if args.out is not None else results.with_name(f"{results.stem}_scores.json")
    checks.output_file(out, "--out", args.overwrite, (".json",))
    if args.device is not None:
        checks.device(args.device)
    if is_mvycb_root(args.dataset):
        return run_mvycb(args, results, out)
    checks.split_folder(args.dataset, args.split)
    return run_bop(args, results, out)


def run_bop(args, results: Path, out: Path) -> int:
    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.metrics.bop_eval import UnknownEstimates, evaluate_results_csv
    from sdt6d_warp.metrics.report import bop_table
    from sdt6d_warp.metrics.results_io import write_scores_json

    with as_usage_errors(BopFormatError, ValueError):  # the readers' messages name the file and line
        try:
            scores = evaluate_results_csv(args.dataset, results, split=args.split, sensor=args.sensor,
                                          exclude_obj_ids=args.exclude, device=args.device,
                                          ignore_unknown=args.ignore_unknown)
        except UnknownEstimates as exc:
            raise UsageError(f"{exc}; --ignore-unknown skips them, as the BOP toolkit does") from None
    print(bop_table(scores))
    print(f"{scores['num_images']} images of {args.dataset} [{args.split}, sensor {scores['sensor']!r}]; "
          f"{scores['num_estimates']} estimates, {scores['num_estimates_unscored']} of objects absent from their "
          f"image, {scores['num_estimates_ignored']} beyond {scores['max_estimates_per_image']} per image"
          + (f"; {scores['num_estimates_unknown']} rows of what the dataset lacks skipped (--ignore-unknown)"
             if scores["num_estimates_unknown"] else ""))
    if scores["objects_without_estimates"]:
        print(f"NOTE: no estimate names the dataset's objects {scores['objects_without_estimates']}: they score 0")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_scores_json(out, scores)
    print(f"wrote {out}")
    return 0


def run_mvycb(args, results: Path, out: Path) -> int:
    from sdt6d_warp.data.mvycb import MvYcbFormatError
    from sdt6d_warp.metrics.mvycb_eval import evaluate_mvycb_csv
    from sdt6d_warp.metrics.report import add_family_table
    from sdt6d_warp.metrics.results_io import write_scores_json

    if args.models_dir is None:
        raise UsageError(f"--dataset {args.dataset} is an MV-YCB folder; --models-dir (YCB-Video models) is needed")
    checks.existing_folder(args.models_dir, "--models-dir")
    split = "val" if args.split == "test" else args.split
    with as_usage_errors(MvYcbFormatError, ValueError):
        scores = evaluate_mvycb_csv(args.dataset, results, args.models_dir, split=split, frames=args.frames,
                                    device=args.device)
    print(add_family_table({**{str(k): v for k, v in scores["per_class"].items()}, "ALL": scores["ALL"]}))
    print(f"{scores['num_scenes']} scenes of {args.dataset} [{split}]")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_scores_json(out, {k: v for k, v in scores.items() if k != "records"})
    print(f"wrote {out}")
    return 0
