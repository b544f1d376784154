"""`sdt6d synth`: write a synthetic multi-view bin-picking dataset in BOP layout, in any rig.

  sdt6d synth --out DIR [--scenes N] [--split train] [--seed S] [--like CONFIG.yaml|CHECKPOINT.pt]
              [--parts NAME ...] [--cameras C] [--image-size W H] [--objects K | --objects MIN MAX]
              [--device cpu|cuda[:N]] [--overwrite] [--no-contact-sheet] [--no-progress]

The rig: the part kinds, the number of cameras (1 and up; camera 0 is the overhead reference),
the image size and the parts per bin. --like takes all four from a training config or a
checkpoint's config (data.parts, cameras, image_size, num_objects), so a test set has the rig a
model trains on; an option given beside --like overrides that one value. Without --like the
defaults are all eight parts, 5 cameras of 640x512 and 20..35 parts a bin.

Writes DIR/models (PLY in mm, models_info.json), DIR/<split>/<scene>/ with per-sensor files,
DIR/camera_<sensor>.json, DIR/synth_info.json and DIR/contact_sheet.png (data.synth), each file
atomically. DIR must be empty or new; a dataset an earlier `sdt6d synth` wrote there is replaced
with --overwrite (its scenes, models and info are removed first); any other content is refused.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import time
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors

DEFAULT_RIG = {"parts": None, "cameras": 5, "image_size": (640, 512), "objects": (20, 35)}
MAX_CAMERAS = 64  # data.synth.CameraRig's bound
BYTES_PER_PIXEL = 0.5  # measured: 16-bit depth and visible masks of one camera image, PNG-compressed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output dataset folder (empty or new)")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--split", default="train", help="split folder name (default train)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--like", type=Path, default=None, metavar="CONFIG.yaml|CHECKPOINT.pt",
                        help="take the rig (parts, cameras, image size, parts per bin) from this config or checkpoint")
    parser.add_argument("--parts", nargs="+", default=None, metavar="NAME", help="part kinds (default: all eight)")
    parser.add_argument("--cameras", type=int, default=None, help="cameras per scene, 1 and up (default 5)")
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                        help="image width and height in pixels (default 640 512)")
    parser.add_argument("--objects", type=int, nargs="+", default=None, metavar="K",
                        help="parts per bin: K, or MIN MAX (default 20 35)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a dataset an earlier `sdt6d synth` wrote in --out")
    parser.add_argument("--no-contact-sheet", action="store_true", help="skip contact_sheet.png")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


# ---------------------------------------------------------------------------------------------
# the rig
# ---------------------------------------------------------------------------------------------
def rig_of(path: Path) -> tuple[dict, str, tuple]:
    """({parts, cameras, image_size, objects}, what it came from, (its training and validation
    seeds)) of a config or checkpoint."""
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.train.checkpoint import CheckpointError, checkpoint_config
    from sdt6d_warp.train.config import load_config

    with as_usage_errors(ConfigError, CheckpointError, FileNotFoundError, prefix="--like: "):
        if path.suffix == ".pt":
            checks.existing_file(path, "--like")
            config = checkpoint_config(path)
        else:
            config = load_config(path)
    d = config.data
    if d.source != "synthetic":
        raise UsageError(f"--like {path}: its data come from {d.source!r} (data.root {d.root}); synth writes the "
                         f"rig of a config on synthetic scenes")
    rig = {"parts": list(d.parts) if d.parts is not None else None, "cameras": d.cameras,
           "image_size": tuple(d.image_size), "objects": tuple(d.num_objects)}
    return rig, f"the rig of {path} (seeds: train {d.train_seed}, validation {d.val_seed})", (d.train_seed, d.val_seed)


def resolve_rig(args) -> tuple[dict, str, tuple]:
    """The rig asked for: --like's (or the defaults), each option given overriding its value."""
    rig, source, seeds = dict(DEFAULT_RIG), "the default rig", ()
    if args.like is not None:
        rig, source, seeds = rig_of(args.like)
    given = {"parts": args.parts, "cameras": args.cameras,
             "image_size": tuple(args.image_size) if args.image_size else None, "objects": args.objects}
    rig.update({k: v for k, v in given.items() if v is not None})
    rig["objects"] = check_objects(rig["objects"])
    return rig, source, seeds


def check_objects(objects) -> tuple[int, int]:
    values = [int(v) for v in (objects if isinstance(objects, (list, tuple)) else [objects])]
    if len(values) not in (1, 2):
        raise UsageError(f"--objects takes K or MIN MAX, got {len(values)} values")
    lo, hi = values[0], values[-1]
    if not 1 <= lo <= hi:
        raise UsageError(f"--objects takes K >= 1, or MIN MAX with 1 <= MIN <= MAX, got {' '.join(map(str, values))}")
    return lo, hi


def check_rig(rig: dict) -> None:
    from sdt6d_warp.data.parts import PART_NAMES

    if rig["parts"] is not None:
        unknown = [p for p in rig["parts"] if p not in PART_NAMES]
        if unknown:
            raise UsageError(f"--parts: unknown part name(s) {unknown}; known: {', '.join(PART_NAMES)}")
        if len(set(rig["parts"])) != len(rig["parts"]):
            raise UsageError(f"--parts names a part twice: {rig['parts']}")
    if not 1 <= rig["cameras"] <= MAX_CAMERAS:
        raise UsageError(f"--cameras must be in 1..{MAX_CAMERAS}, got {rig['cameras']}")
    if min(rig["image_size"]) < 8:
        raise UsageError(f"--image-size must be at least 8 x 8 pixels, got {rig['image_size'][0]} {rig['image_size'][1]}")


def is_split_name(split) -> bool:
    return isinstance(split, str) and bool(re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", split)) and split != "models"


def check_split(split: str) -> str:
    if not is_split_name(split):
        raise UsageError(f"--split {split!r}: expected a folder name of letters, digits, '_', '.' or '-' "
                         f"(and not 'models')")
    return split


def disk_estimate(scenes: int, cameras: int, image_size) -> str:
    mb = scenes * cameras * image_size[0] * image_size[1] * BYTES_PER_PIXEL / 1e6 + 0.2  # + the models
    return f"{mb / 1e3:.1f} GB" if mb >= 1e3 else f"{mb:.0f} MB" if mb >= 1 else "1 MB or less"


# ---------------------------------------------------------------------------------------------
# the output folder
# ---------------------------------------------------------------------------------------------
def previous_dataset(out: Path) -> dict | None:
    """synth_info.json of a dataset written here before, None for an empty or new folder;
    UsageError for a folder with anything else in it."""
    if not out.is_dir() or not any(out.iterdir()):
        return None
    info_path = out / "synth_info.json"
    try:
        info = json.loads(info_path.read_text())
        if not isinstance(info, dict) or info.get("generator") != "sdt6d_warp.data.synth":
            raise ValueError
    except (OSError, ValueError):
        raise UsageError(f"--out {out}: the folder holds files that sdt6d synth did not write; choose an empty or "
                         f"new folder") from None
    return info


def remove_dataset(out: Path, info: dict) -> None:
    """The files of the dataset synth_info describes: its split, models, cameras, contact sheet."""
    split = info.get("split")
    for name in ("models", split) if is_split_name(split) else ("models",):
        shutil.rmtree(out / name, ignore_errors=True)
    for path in [*out.glob("camera_*.json"), out / "contact_sheet.png", out / "synth_info.json"]:
        path.unlink(missing_ok=True)


def run(args: argparse.Namespace) -> int:
    checks.at_least(args.scenes, 1, "--scenes")
    checks.at_least(args.seed, 0, "--seed")
    check_split(args.split)
    rig, source, seeds = resolve_rig(args)
    check_rig(rig)
    out = checks.output_folder(args.out, "--out")
    previous = previous_dataset(out)
    if previous is not None and not args.overwrite:
        raise UsageError(f"--out {out}: holds a dataset ({previous.get('num_scenes')} scene(s) of split "
                         f"{previous.get('split')!r}); --overwrite replaces it")
    device = checks.device(args.device, torch_needed=False)

    from tqdm import tqdm

    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset

    library = PartLibrary(rig["parts"])
    width, height = rig["image_size"]
    print(f"sdt6d synth: {args.scenes} scenes x {rig['cameras']} cameras of {width}x{height}, "
          f"{rig['objects'][0]}..{rig['objects'][1]} parts a bin of {', '.join(p.name for p in library.parts)} "
          f"({source}); seed {args.seed}, split {args.split}; about "
          f"{disk_estimate(args.scenes, rig['cameras'], rig['image_size'])} in {out}", flush=True)
    if args.seed in seeds:
        print(f"NOTE: seed {args.seed} is a seed that {args.like} trains or validates on: these are scenes it has "
              f"seen; another --seed gives held-out ones", flush=True)
    if previous is not None:
        remove_dataset(out, previous)
    generator = SceneGenerator(library=library, rig=CameraRig(num_cameras=rig["cameras"], image_sizes=((width, height),)),
                               num_objects=rig["objects"], device=device)
    began = time.perf_counter()
    with tqdm(total=args.scenes, desc="synth", unit="scene", disable=args.no_progress, leave=False) as bar:
        samples = write_bop_dataset(generator, out, args.scenes, seed=args.seed, split=args.split,
                                    contact_sheet=not args.no_contact_sheet, on_scene=lambda _k: bar.update(1))
    parts = sum(s.num_objects for s in samples)
    print(f"wrote {len(samples)} scenes x {rig['cameras']} cameras ({parts} parts) to {out} in "
          f"{time.perf_counter() - began:.1f} s")
    return 0
