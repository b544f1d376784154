"""The `sdt6d` command line: one sub-command per job, each implemented in its own module.

  sdt6d demo     the whole job on held-out synthetic scenes: fuse, predict, score (AP), picture + PLY
  sdt6d synth    generate a synthetic multi-view bin-picking dataset in BOP layout
  sdt6d fuse     one multi-view group of a BOP dataset fused (sparse TSDF or point cloud) as PLY / NPZ
  sdt6d train    train the network from a YAML config
  sdt6d predict  checkpoint + BOP dataset -> BOP results CSV
  sdt6d eval     score BOP-format pose estimates (BOP24 AP) against a BOP dataset (alias eval-bop)

Sub-command modules are imported only when chosen, so `sdt6d --help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module with `add_arguments(parser)` and `run(args)`, one-line help)
COMMANDS = {
    "demo": ("sdt6d_warp.demo", "held-out synthetic bins: fuse, predict, score (AP), write overlay.png + fused.ply"),
    "synth": ("sdt6d_warp.data.synth_cli", "generate a synthetic multi-view bin-picking dataset (BOP layout)"),
    "fuse": ("sdt6d_warp.fuse_cli", "fuse one multi-view group of a BOP dataset (sparse TSDF or point cloud) to PLY / NPZ"),
    "train": ("sdt6d_warp.train.train_cmd", "train SDT-6D from a YAML config (checkpoints, TensorBoard, validation)"),
    "predict": ("sdt6d_warp.train.predict_cmd", "run a checkpoint over a BOP dataset and write the BOP results CSV"),
    "eval": ("sdt6d_warp.metrics.eval_cli", "score BOP-format pose estimates (BOP24 AP: MSSD, MSPD, MSSD mm)"),
    "eval-bop": ("sdt6d_warp.metrics.eval_cli", "the same as eval (the earlier name)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="sdt6d", description="SDT-6D sparse 3D toolkit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser.print_help()
        return 0 if (not argv or argv[0] in ("-h", "--help")) else 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    cmd_parser = argparse.ArgumentParser(prog=f"sdt6d {name}", description=COMMANDS[name][1])
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
