"""The accuracy suite: a checkpoint scored on fixed, versioned held-out bins of three clutter levels.

Levels (sdt6d_warp/suite_levels.py, suite version bins-v1), in the checkpoint's rig and parts,
every kind of part in a bin as far as it holds parts:
  sparse   5-10 parts a bin    seed 7101
  typical  15-25 parts a bin   seed 7201
  full     30-40 parts a bin   seed 7301   (touching and stacked)
These seeds are disjoint from every training and validation seed of train/configs/ (train_seed 0,
val_seed 1000), the demo's 4242 and the held-out 3000 of benchmarks/RESULTS.md; a checkpoint
trained or validated on one is refused.

Per level the report gives AP (BOP24: the mean of the MSSD and MSPD APs), AP25 (the MSSD AP),
AP25mm, the per-object table (object, AP, AP_MSSD, AP_MSPD, as the SDT-6D paper's Table 2),
recall at MSSD < 0.2 x diameter against visible fraction (bins of 0.1; a PNG with one line per
level), seconds per scene for fusion, forward, decoding and ICP, and the peak memory, with the
device named. The scoring is `sdt6d eval`'s own: `sdt6d eval --dataset OUT/datasets/<level>
--results OUT/results/<level>.csv` prints the same figures.

  python benchmarks/accuracy_suite.py --out suite_out                       # the shipped checkpoint
  python benchmarks/accuracy_suite.py --checkpoint RUN/best.pt --out suite_out --device cuda:0
  python benchmarks/accuracy_suite.py --compare A/suite_report.json B/suite_report.json

Writes OUT/suite_report.json and OUT/suite_report_recall.png (atomically), the generated
datasets under OUT/datasets/ and the BOP result CSVs under OUT/results/.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from _common import device_name


def parse_args(argv=None):
    from sdt6d_warp.shipped import PRETRAINED
    from sdt6d_warp.suite_levels import DEFAULT_BINS, LEVELS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=PRETRAINED,
                    help=f"checkpoint to score (default the shipped {PRETRAINED.name})")
    ap.add_argument("--out", type=Path, default=Path("suite_out"), help="output folder (default suite_out)")
    ap.add_argument("--bins", type=int, default=DEFAULT_BINS, help=f"bins per level (default {DEFAULT_BINS})")
    ap.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS), help="levels to run (default all)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    ap.add_argument("--cpu-threads", type=int, default=1, help="torch threads on the CPU (default 1)")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A.json", "B.json"),
                    help="print two reports side by side and exit")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from sdt6d_warp.suite_report import compare_reports, format_report, read_report, write_report

    if args.compare:
        try:
            a, b = (read_report(p) for p in args.compare)
        except (FileNotFoundError, ValueError) as exc:
            print(f"accuracy_suite: --compare: {exc}", file=sys.stderr)
            return 2
        print(compare_reports(a, b))
        return 0

    import torch

    from sdt6d_warp.suite import SuiteError, run_suite
    from sdt6d_warp.suite_levels import levels_named

    try:
        if args.cpu_threads < 1:
            raise SuiteError(f"--cpu-threads must be at least 1, got {args.cpu_threads}")
        if args.bins < 1:
            raise SuiteError(f"--bins must be at least 1, got {args.bins}")
        if args.out.exists() and not args.out.is_dir():
            raise SuiteError(f"--out {args.out}: exists and is not a folder")
        if args.device == "cpu":
            torch.set_num_threads(args.cpu_threads)
        report = run_suite(args.checkpoint, args.out, levels_named(args.levels), args.bins, args.device,
                           device_name(args.device), progress=not args.no_progress)
    except (SuiteError, ValueError) as exc:
        print(f"accuracy_suite: {exc}", file=sys.stderr)
        return 2
    json_path, png = write_report(report, args.out / "suite_report.json")
    print(format_report(report))
    print(f"\nwrote {json_path} and {png} ({report['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
