"""`sdt6d train` and `sdt6d predict` (also `python -m sdt6d_warp.train`).

  sdt6d train --config FILE [--out DIR] [--resume CKPT] [--device cuda:0] [--set key=value ...]
              [--max-steps N] [--time-limit SECONDS]
  sdt6d predict --checkpoint CKPT --dataset DIR [--split test] [--out results.csv] [--device] [--models-dir]

Errors a user makes (a missing file, an unknown config key, a checkpoint of another config or one
that cannot be read, CUDA asked for where there is none) print one line and exit with status 2,
without a traceback. A run stopped by a NaN or infinite loss prints its one line (the term, the
step, the scenes) and the last good checkpoint, and exits with status 1.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


class UsageError(Exception):
    """A mistake in the command's arguments or inputs, reported in one line."""


def check_device(device: str) -> str:
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {device}: this torch build sees no CUDA device (torch {torch.__version__})")
    if not (device == "cpu" or device.startswith("cuda")):
        raise UsageError(f"--device must be cpu or cuda[:N], got {device!r}")
    return device


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML config (a path, or a shipped name such as tiny.yaml)")
    p.add_argument("--out", default="runs/sdt6d", help="run folder: checkpoints, config.yaml, tb/ (default runs/sdt6d)")
    p.add_argument("--resume", default=None, help="checkpoint to continue from (e.g. RUN/last.pt)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.epochs=2 (repeatable)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (checkpoint kept)")
    p.add_argument("--time-limit", type=float, default=None, help="stop after this many seconds (checkpoint kept)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--gpus", type=int, default=1,
                   help="GPUs of this host for data-parallel training (starts torchrun with one process each)")


def _train_argv(args) -> list[str]:
    """The arguments of one torchrun process: the same run, without --gpus."""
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


def run_train(args) -> int:
    from sdt6d_warp.model.config import ConfigError

    from .checkpoint import CheckpointError
    from .config import load_config
    from .distributed import cleanup, from_environment, launch, setup
    from .loop import NonFiniteLoss, Trainer

    if args.gpus > 1 and not from_environment().enabled:
        import torch

        if not torch.cuda.is_available() or torch.cuda.device_count() < args.gpus:
            found = torch.cuda.device_count() if torch.cuda.is_available() else 0
            print(f"sdt6d train: --gpus {args.gpus}: this host has {found} CUDA device(s)", file=sys.stderr)
            return 2
        return launch(args.gpus, _train_argv(args))
    try:
        device = check_device(args.device)
        config = load_config(args.config, args.overrides)
        if args.resume is not None and not Path(args.resume).is_file():
            raise UsageError(f"--resume {args.resume}: no such checkpoint")
        ctx, device = setup(device)
        trainer = Trainer(config, args.out, device, resume=args.resume, progress=not args.no_progress, dist_ctx=ctx)
    except (UsageError, ConfigError, CheckpointError, FileNotFoundError) as exc:
        print(f"sdt6d train: {exc}", file=sys.stderr)
        return 2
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


def add_predict_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--dataset", required=True, help="BOP dataset folder (or an MV-YCB SymMovCam folder)")
    p.add_argument("--models-dir", default=None, help="MV-YCB only: YCB-Video models (default: the config's)")
    p.add_argument("--split", default="test")
    p.add_argument("--out", default="results.csv", help="BOP results CSV to write")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")


def run_predict(args) -> int:
    import torch

    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.metrics.mvycb_eval import is_mvycb_root

    from .checkpoint import load_model
    from .data import BopScenes
    from .loop import build_objects
    from .predict import Predictor

    try:
        device = check_device(args.device)
        if not Path(args.dataset).is_dir():
            raise UsageError(f"--dataset {args.dataset}: no such folder")
        model, config, _step = load_model(args.checkpoint, device)
        config.data.root = args.dataset
        if is_mvycb_root(args.dataset):  # MV-YCB SymMovCam: sequences of the checkpoint's frames
            from .mvycb import MvYcbScenes

            config.data.source = "mvycb"
            config.data.models_dir = args.models_dir or config.data.models_dir
            if config.data.models_dir is None:
                raise UsageError(f"--dataset {args.dataset} is an MV-YCB folder: --models-dir (YCB-Video models) is needed")
            objects, _ = build_objects(config)
            scenes = MvYcbScenes(config.data, "val" if args.split == "test" else args.split, objects)
        else:
            objects, _ = build_objects(config, split=args.split)
            scenes = BopScenes(config.data, args.split, objects)
    except (UsageError, ConfigError, FileNotFoundError, ValueError, BopFormatError) as exc:
        print(f"sdt6d predict: {exc}", file=sys.stderr)
        return 2
    predictor = Predictor(model, objects.to(device), config, device)
    with torch.no_grad():
        n = predictor.predict_dataset(scenes, args.out, progress=not args.no_progress)
    print(f"wrote {n} estimates for {len(scenes)} groups to {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m sdt6d_warp.train", description="train SDT-6D")
    add_train_arguments(parser)
    return run_train(parser.parse_args(argv))
