"""`sdt6d demo`: the whole job on held-out synthetic bins, from nothing to printed AP and a picture.

  sdt6d demo [--out DIR] [--device cpu|cuda:0] [--scenes N] [--checkpoint FILE] [--overwrite]

The job itself is sdt6d_warp.demo.run_demo (its docstring says what it does and writes); this
module checks the options first: the numbers, the device, the model (a checkpoint of this
project, trained on synthetic scenes, whose weights fit its config; or the config a stand-in
trains), the seed (never one the model trained or validated on) and DIR (a folder; the outputs of
an earlier demo there need --overwrite, and anything else in DIR/dataset is refused).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors

OUTPUTS = ("results.csv", "scores.json", "overlay.png", "fused.ply", "fallback_model.pt", "dataset")
MANY_SCENES = 20  # above this the demo says how much disk the scenes take before it starts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier demo's outputs in --out")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    parser.add_argument("--scenes", type=int, default=4, help="held-out scenes to generate and score (default 4)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="model file (default: the shipped pretrained/demo.pt, else a stand-in trained here)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the held-out scenes (default: the demo's)")
    parser.add_argument("--show", type=int, default=0, help="which scene overlay.png and fused.ply show (default 0)")
    parser.add_argument("--min-score", type=float, default=0.3,
                        help="estimates drawn in the pictures score at least this (all are scored; default 0.3)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="camera image size instead of the checkpoint config's")
    parser.add_argument("--fallback-config", default="cpu-small.yaml",
                        help="config the stand-in trains when no checkpoint is there (default cpu-small.yaml)")
    parser.add_argument("--stand-in", action="store_true",
                        help="train a stand-in (--fallback-config) even where a checkpoint ships, to see training run")
    parser.add_argument("--train-seconds", type=float, default=180.0,
                        help="time limit of the stand-in's training (default 180)")
    parser.add_argument("--cpu-threads", type=int, default=1,
                        help="torch threads on the CPU (default 1: the sparse layers gain little from more, and "
                             "spinning threads slow shared cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_numbers(args) -> None:
    checks.at_least(args.scenes, 1, "--scenes")
    if not 0 <= args.show < args.scenes:
        raise UsageError(f"--show must be a scene index in 0..{args.scenes - 1}, got {args.show}")
    if args.image_size is not None and min(args.image_size) < 16:
        raise UsageError(f"--image-size must be at least 16 x 16 pixels, got {args.image_size[0]} {args.image_size[1]}")
    if not 0 <= args.min_score <= 1:
        raise UsageError(f"--min-score must be in [0, 1], got {args.min_score}")
    checks.positive(args.train_seconds, "--train-seconds", "seconds")
    checks.at_least(args.cpu_threads, 1, "--cpu-threads")


def check_out(out: Path, overwrite: bool) -> Path:
    checks.output_folder(out, "--out")
    earlier = [name for name in OUTPUTS if (out / name).exists()]
    if earlier and not overwrite:
        raise UsageError(f"--out {out}: holds an earlier demo's {', '.join(earlier)}; --overwrite replaces them")
    dataset = out / "dataset"
    if dataset.exists() and not (dataset / "synth_info.json").is_file():
        raise UsageError(f"--out {out}: {dataset} is not a dataset the demo wrote; choose another --out")
    return out


def model_config(args, device: str):
    """The config of the model the demo will run: the checkpoint's (checked to load), or the one a
    stand-in trains."""
    from sdt6d_warp.demo import PRETRAINED
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.train.config import load_config

    if args.checkpoint is not None:
        return checks.model_checkpoint(args.checkpoint, "--checkpoint", device)[1], f"--checkpoint {args.checkpoint}"
    if PRETRAINED.is_file() and not args.stand_in:
        return checks.model_checkpoint(PRETRAINED, "the shipped checkpoint", device)[1], f"the shipped {PRETRAINED.name}"
    with as_usage_errors(ConfigError, FileNotFoundError, prefix="--fallback-config: "):
        return load_config(args.fallback_config), f"--fallback-config {args.fallback_config}"


def run(args: argparse.Namespace) -> int:
    from sdt6d_warp.demo import DEFAULT_SEED, DemoError, DemoOptions, run_demo

    from .synth import disk_estimate

    check_numbers(args)
    device = checks.device(args.device)
    out = check_out(args.out, args.overwrite)
    config, named = model_config(args, device)
    seed = DEFAULT_SEED if args.seed is None else args.seed
    d = config.data
    if d.source != "synthetic":
        raise UsageError(f"{named} was trained on {d.source!r} data; the demo needs a model of synthetic scenes")
    if seed in (d.train_seed, d.val_seed):
        raise UsageError(f"--seed {seed} is a seed {named} trains or validates on; choose a held-out one")
    if args.scenes > MANY_SCENES:
        size = tuple(args.image_size or d.image_size)
        print(f"NOTE: --scenes {args.scenes}: about {disk_estimate(args.scenes, d.cameras, size)} of scenes in "
              f"{out / 'dataset'}; the progress bars show the time left", flush=True)
    options = DemoOptions(out=out, device=device, scenes=args.scenes, checkpoint=args.checkpoint, seed=seed,
                          show=args.show, min_score=args.min_score,
                          image_size=tuple(args.image_size) if args.image_size else None,
                          fallback_config=args.fallback_config, stand_in=args.stand_in,
                          train_seconds=args.train_seconds, cpu_threads=args.cpu_threads,
                          no_progress=args.no_progress)
    with as_usage_errors(DemoError):
        return run_demo(options)
