"""The `sdt6d` command line: one sub-command per job, one module each in this package.

  sdt6d synth    write a synthetic multi-view bin-picking dataset (BOP layout) in any rig
  sdt6d fuse     one multi-view group of a BOP dataset fused (sparse TSDF or point cloud) as PLY / NPZ
  sdt6d train    train the network from a YAML config
  sdt6d predict  checkpoint + BOP dataset -> BOP results CSV
  sdt6d eval     score BOP-format pose estimates (BOP24 AP) against a BOP dataset (alias eval-bop)
  sdt6d demo     the whole job on held-out synthetic scenes: fuse, predict, score, picture + PLY

Each command module has add_arguments(parser) and run(args) -> exit status; it checks every
input before work starts and imports the library inside run, so building the parser (and
`sdt6d --help`) loads neither torch nor Warp nor numpy.

The error convention lives here alone: a UsageError (the user's mistake, including an argument
the parser rejects) prints one line `sdt6d COMMAND: message` on stderr and exits with status 2;
any other exception prints its traceback and exits with status 1; an interrupt exits with 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from .errors import UsageError

# name -> (module with add_arguments(parser) and run(args), one-line help)
COMMANDS = {
    "synth": ("sdt6d_warp.commands.synth", "write a synthetic multi-view bin-picking dataset (BOP layout) in any rig"),
    "fuse": ("sdt6d_warp.commands.fuse", "fuse one multi-view group of a BOP dataset (sparse TSDF or point cloud) "
                                         "to PLY / NPZ"),
    "train": ("sdt6d_warp.commands.train", "train SDT-6D from a YAML config (checkpoints, TensorBoard, validation)"),
    "predict": ("sdt6d_warp.commands.predict", "run a checkpoint over a BOP dataset and write the BOP results CSV"),
    "eval": ("sdt6d_warp.commands.eval", "score BOP-format pose estimates (BOP24 AP: MSSD, MSPD, MSSD mm)"),
    "demo": ("sdt6d_warp.commands.demo", "held-out synthetic bins: fuse, predict, score (AP), write overlay.png + "
                                         "fused.ply"),
}
ALIASES = {"eval-bop": "eval"}  # the earlier name


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are UsageErrors (one line, status 2, like every other
    mistake) instead of a usage block and SystemExit."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sdt6d", description="SDT-6D: multi-view 6D pose estimation in bin picking. A mistake in "
                     "the arguments or inputs prints one line and exits with status 2.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        aliases = [alias for alias, target in ALIASES.items() if target == name]
        command = sub.add_parser(name, aliases=aliases, help=help_text, description=module.__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(command)
        command.set_defaults(run=module.run)
    return parser


def command_name(argv: list[str]) -> str:
    """'sdt6d train' for argv of the train command (an alias by its command's name), else 'sdt6d'."""
    first = argv[0] if argv else ""
    first = ALIASES.get(first, first)
    return f"sdt6d {first}" if first in COMMANDS else "sdt6d"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    prog = command_name(argv)
    try:
        parser = build_parser()
        if not argv:
            parser.print_help()
            return 0
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help printed its text
            return int(exc.code or 0)
        if getattr(args, "run", None) is None:
            raise UsageError("a command is needed (see sdt6d --help)")
        return int(args.run(args) or 0)
    except UsageError as exc:
        print(f"{prog}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - an internal failure: the whole traceback, for a bug report
        traceback.print_exc()
        print(f"{prog}: internal error (the traceback above); this is a bug, not a mistake in the arguments",
              file=sys.stderr)
        return 1
