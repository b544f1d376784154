"""`sdt6d fuse`: the fused scene of one multi-view group of a BOP dataset, as PLY or NPZ.

  sdt6d fuse --dataset DIR --scene S [--group G] --out FILE.ply|FILE.npz [--tsdf | --pc]
             --voxel-size V [--split test] [--device cpu|cuda:N] [--depth-max M] [--overwrite]

--tsdf (the default): every observed voxel of the sparse TSDF with its phi in [-1, 1], the
network's TSDF input; --pc: the back-projected points of all views averaged per voxel of V
(sdt6d_warp.fuse.fuse_group). The group is the G-th multi-view group of scene S in the dataset's
order (data.bop.BopDataset: the targets file of a test split, else one group per image id); depth
in the dataset's units is read as metres by the loader, and a depth_scale that is not a positive
finite number is refused naming the file and the image.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="BOP dataset folder")
    parser.add_argument("--scene", required=True, type=int, help="scene id (the 6-digit folder's number)")
    parser.add_argument("--group", type=int, default=0,
                        help="which multi-view group of the scene, 0-based in the dataset's order (default 0)")
    parser.add_argument("--out", required=True, type=Path, help="output file: .ply or .npz")
    kind = parser.add_mutually_exclusive_group()
    kind.add_argument("--tsdf", dest="representation", action="store_const", const="tsdf",
                      help="sparse TSDF voxels with phi (default)")
    kind.add_argument("--pc", dest="representation", action="store_const", const="pc",
                      help="back-projected points averaged per voxel")
    parser.set_defaults(representation="tsdf")
    parser.add_argument("--voxel-size", required=True, type=float, help="voxel size in metres, e.g. 0.002")
    parser.add_argument("--split", default="test", help="split folder (default test)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    parser.add_argument("--depth-max", type=float, default=3.0, help="ignore depth beyond this many metres (default 3)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def group_of_scene(dataset, scene: int, group: int) -> int:
    """The dataset index of the `group`-th multi-view group of `scene`."""
    if scene not in dataset.scene_dirs:
        known = sorted(dataset.scene_dirs)
        shown = ", ".join(map(str, known[:10])) + (", ..." if len(known) > 10 else "")
        raise UsageError(f"--scene {scene}: no such scene in {dataset.split_dir} (scenes: {shown})")
    indices = [i for i, (sid, _) in enumerate(dataset.groups) if sid == scene]
    if not 0 <= group < len(indices):
        raise UsageError(f"--group {group}: scene {scene} has {len(indices)} multi-view group(s) "
                         f"(0..{len(indices) - 1})")
    return indices[group]


def run(args: argparse.Namespace) -> int:
    from sdt6d_warp.fuse import SUFFIXES

    out = checks.output_file(args.out, "--out", args.overwrite, SUFFIXES)
    checks.positive(args.voxel_size, "--voxel-size", "metres")
    checks.positive(args.depth_max, "--depth-max", "metres")
    checks.existing_folder(args.dataset, "--dataset")
    checks.split_folder(args.dataset, args.split)
    device = checks.device(args.device, torch_needed=False)

    from sdt6d_warp.data.bop import BopDataset, BopFormatError
    from sdt6d_warp.fuse import fuse_group, write_point_file

    with as_usage_errors(BopFormatError):
        dataset = BopDataset(args.dataset, split=args.split, load_masks=False)
        sample = dataset[group_of_scene(dataset, args.scene, args.group)]
    points, phi = fuse_group(sample, args.representation, args.voxel_size, device, args.depth_max)
    views = ", ".join(f"{s or 'depth'}/{i:06d}" for s, i in zip(sample.sensors, sample.image_ids))
    what = "TSDF voxels" if phi is not None else "points"
    meta = {"representation": args.representation, "voxel_size": args.voxel_size, "scene_id": args.scene,
            "group": args.group, "views": views, "frame": "world, metres"}
    out.parent.mkdir(parents=True, exist_ok=True)
    write_point_file(out, points, {"phi": phi} if phi is not None else None, meta)
    print(f"sdt6d fuse: {len(sample.depths)} views ({views}) -> {len(points)} {what} at {args.voxel_size * 1e3:g} mm "
          f"-> {out}")
    return 0
