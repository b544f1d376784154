"""`sdt6d train` (also `python -m sdt6d_warp.train`): train SDT-6D from a YAML config.

  sdt6d train --config FILE [--out RUN] [--resume CKPT | --overwrite] [--device cuda:0]
              [--set key=value ...] [--max-steps N] [--time-limit SECONDS] [--gpus N]

The run folder RUN gets last.pt, best.pt, config.yaml, validation.png and TensorBoard events in
tb/ (train.loop.Trainer). A folder that already holds a run is refused, so two runs never mix
their checkpoints or events: --resume RUN/last.pt continues that run in it, --overwrite removes
the old run's files (those five; RUN_FILES) first. Before anything is removed or written, the config is
loaded and checked (keys, types, num_classes against the parts, heads against widths), the data
it names are looked up (data.root, its splits, models_dir) and a checkpoint to resume is checked
to be a training checkpoint of the same config.

A run stopped by a NaN or infinite loss prints one line (the term, the step, the scenes) and the
last good checkpoint, and exits with status 1.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors

RUN_FILES = ("last.pt", "best.pt", "config.yaml", "validation.png", "tb")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML config (a path, or a shipped name such as tiny.yaml)")
    p.add_argument("--out", type=Path, default=Path("runs/sdt6d"),
                   help="run folder: checkpoints, config.yaml, tb/ (default runs/sdt6d)")
    p.add_argument("--resume", type=Path, default=None, help="training checkpoint to continue from (e.g. RUN/last.pt)")
    p.add_argument("--overwrite", action="store_true", help="remove an earlier run's files in --out first")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.epochs=2 (repeatable)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (checkpoint kept)")
    p.add_argument("--time-limit", type=float, default=None, help="stop after this many seconds (checkpoint kept)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--gpus", type=int, default=1,
                   help="GPUs of this host for data-parallel training (starts torchrun with one process each)")


def load_checked_config(path, overrides):
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.train.config import load_config

    with as_usage_errors(ConfigError, FileNotFoundError):  # both name the file (and the key or override)
        return load_config(path, overrides)


def check_data(config, where: str) -> None:
    """The dataset folders the config's data section names exist."""
    d = config.data
    if d.source == "synthetic":
        return
    root = Path(d.root)
    if not root.is_dir():
        raise UsageError(f"data.root {root} ({where}): no such folder")
    if d.source == "bop":
        splits = [d.train_split] + ([d.val_split] if d.val_scenes else [])
        for key, split in zip(("data.train_split", "data.val_split"), splits):
            if not (root / split).is_dir():
                raise UsageError(f"{key} {split} ({where}): no folder {root / split}")
        if not (root / "models" / "models_info.json").is_file():
            raise UsageError(f"data.root {root} ({where}): no models/models_info.json")
    elif not Path(d.models_dir).is_dir():
        raise UsageError(f"data.models_dir {d.models_dir} ({where}): no such folder")


def run_files(out: Path) -> list[str]:
    return [name for name in RUN_FILES if (out / name).exists()] if out.is_dir() else []


def check_run_folder(out: Path, resume: Path | None, overwrite: bool) -> list[str]:
    """The earlier run's files that --overwrite will remove (none otherwise); UsageError where a
    new run would mix with an earlier one."""
    checks.output_folder(out, "--out")
    found = run_files(out)
    resume_inside = resume is not None and resume.resolve().parent == out.resolve()
    if overwrite:
        if resume_inside and resume.name in RUN_FILES:
            raise UsageError(f"--overwrite would remove {resume}, the checkpoint --resume continues from; resume "
                             f"without --overwrite, or into another --out")
        return found
    if found and not resume_inside:
        shown = ", ".join(f + ("/" if (out / f).is_dir() else "") for f in found)
        what = "holds another run" if resume is not None else "holds a run"
        raise UsageError(f"--out {out}: {what} ({shown}); --resume {out / 'last.pt'} continues it, "
                         f"--overwrite replaces it")
    return []


def remove_run(out: Path, names: list[str]) -> None:
    for name in names:
        path = out / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def _torchrun_argv(args) -> list[str]:
    """The arguments of one torchrun process: the same run, without --gpus (the launcher has
    checked the run folder and removed what --overwrite asked for)."""
    argv = ["--config", str(args.config), "--out", str(args.out), "--device", "cuda"]
    if args.resume:
        argv += ["--resume", str(args.resume)]
    for item in args.overrides:
        argv += ["--set", item]
    if args.max_steps is not None:
        argv += ["--max-steps", str(args.max_steps)]
    if args.time_limit is not None:
        argv += ["--time-limit", str(args.time_limit)]
    if args.no_progress:
        argv.append("--no-progress")
    return argv


def run(args: argparse.Namespace) -> int:
    from sdt6d_warp.train.distributed import from_environment

    checks.at_least(args.gpus, 1, "--gpus")
    if args.max_steps is not None:
        checks.at_least(args.max_steps, 1, "--max-steps")
    if args.time_limit is not None:
        checks.positive(args.time_limit, "--time-limit", "seconds")
    launching = args.gpus > 1 and not from_environment().enabled
    if launching:  # torchrun's processes take cuda:0 .. cuda:N-1
        import torch

        found = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if found < args.gpus:
            raise UsageError(f"--gpus {args.gpus}: this host has {found} CUDA device(s) torch can use")
    device = checks.device("cuda" if launching else args.device)
    config = load_checked_config(args.config, args.overrides)
    check_data(config, f"config {args.config}")
    # under torchrun every rank runs this; rank 0 alone owns the run folder
    owner = from_environment().is_main
    stale = check_run_folder(args.out, args.resume, args.overwrite) if owner else []
    if args.resume is not None:
        from sdt6d_warp.model.config import ConfigError
        from sdt6d_warp.train.checkpoint import CheckpointError, load_resumable

        checks.existing_file(args.resume, "--resume")
        with as_usage_errors(CheckpointError, ConfigError, prefix="--resume: "):
            load_resumable(args.resume, config)
    if stale:
        print(f"sdt6d train: --overwrite: removing the earlier run's {', '.join(stale)} in {args.out}", flush=True)
        remove_run(args.out, stale)
    if launching:
        from sdt6d_warp.train.distributed import launch

        return launch(args.gpus, _torchrun_argv(args))
    return fit(args, config, device)


def fit(args, config, device: str) -> int:
    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.data.mvycb import MvYcbFormatError
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.train.checkpoint import CheckpointError
    from sdt6d_warp.train.distributed import cleanup, setup
    from sdt6d_warp.train.loop import NonFiniteLoss, Trainer

    ctx, device = setup(device)
    with as_usage_errors(BopFormatError, MvYcbFormatError, CheckpointError, ConfigError):
        trainer = Trainer(config, args.out, device, resume=args.resume, progress=not args.no_progress, dist_ctx=ctx)
    try:
        trainer.fit(max_steps=args.max_steps, time_limit=args.time_limit)
        cleanup()
    except NonFiniteLoss as exc:
        last = trainer.out_dir / "last.pt"
        kept = f"last good checkpoint {last}" if last.is_file() else "no checkpoint was written"
        print(f"sdt6d train: stopped: {exc}; {kept}", file=sys.stderr)
        return 1
    last = trainer.history[-1] if trainer.history else {}
    summary = ", ".join(f"{k} {last[k]:.3f}" for k in ("AP", "AP25", "AP25mm") if k in last)
    print(f"trained to step {trainer.global_step} (epoch {trainer.epoch}); checkpoint {trainer.out_dir / 'last.pt'}"
          + (f"; last validation: {summary}" if summary else ""))
    return 0
