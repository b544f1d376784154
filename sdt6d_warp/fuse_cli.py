"""`sdt6d fuse`: the fused scene of one multi-view group of a BOP dataset, as PLY or NPZ.

  sdt6d fuse --dataset DIR --scene S [--group G] --out FILE [--tsdf | --pc] --voxel-size V
             [--split test] [--device cpu|cuda:N] [--depth-max M]

--tsdf (the default): the sparse TSDF read-out P_sdf of every observed voxel, the network's
TSDF input (tsdf.SparseTSDF with the model's settings: truncation 8 voxels, blocks of the
surface points, all views in one integration), each voxel centre with its phi in [-1, 1].
--pc: the back-projected points of all views averaged per voxel of V (tsdf.fuse_point_cloud).
The group is the G-th multi-view group of scene S in the dataset's order (data.bop.BopDataset:
the targets file of a test split, else one group per image id); depth in the dataset's units is
read as metres by the loader.

The output's suffix picks the format: .ply (binary little-endian; float x y z, and float phi for
the TSDF) or .npz (points (M, 3) float32, phi (M,) float32 for the TSDF, and the settings). Both
are written atomically. A mistake in the arguments or the dataset prints one line and exits 2.
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes

SUFFIXES = (".ply", ".npz")


class FuseError(Exception):
    """A mistake in the arguments or the inputs, reported in one line."""


def write_point_file(path, points: np.ndarray, fields: dict | None = None, meta: dict | None = None) -> None:
    """Points (M, 3) with per-point `fields` {name: (M,) array} as PLY or NPZ by the suffix of
    `path`, written atomically. PLY keeps each field's dtype (float32, int32 and uint8; others
    become float32; uint8 red / green / blue are what viewers read as colour) and writes `meta`
    {name: value} as comment lines; NPZ stores the fields and `meta` as arrays of their names."""
    path = Path(path)
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = {k: np.asarray(v).reshape(-1) for k, v in (fields or {}).items()}
    for k, v in fields.items():
        if len(v) != len(points):
            raise ValueError(f"field {k!r} has {len(v)} values for {len(points)} points")
    if path.suffix == ".npz":
        buf = io.BytesIO()
        np.savez(buf, points=points, **fields, **{k: np.asarray(v) for k, v in (meta or {}).items()})
        atomic_write_bytes(path, buf.getvalue())
        return
    if path.suffix != ".ply":
        raise ValueError(f"{path}: the suffix must be one of {', '.join(SUFFIXES)}")
    ply_types = {np.dtype("float32"): "float", np.dtype("int32"): "int", np.dtype("uint8"): "uchar"}
    columns = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    for k, v in fields.items():
        if v.dtype not in ply_types:
            v = v.astype(np.float32)
        columns.append((k, v))
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {k}: {v}" for k, v in (meta or {}).items()),
              f"element vertex {len(points)}", *(f"property {ply_types[v.dtype]} {k}" for k, v in columns),
              "end_header"]
    rows = np.empty(len(points), dtype=[(k, v.dtype.newbyteorder("<")) for k, v in columns])
    for k, v in columns:
        rows[k] = v
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + rows.tobytes())


def fuse_group(sample, representation: str, voxel_size: float, device: str = "cpu", depth_max: float = 3.0):
    """(points (M, 3) float32, phi (M,) float32 or None) of a MultiViewSample (depths in metres)."""
    from .tsdf import SparseTSDF, fuse_point_cloud

    depths = [np.ascontiguousarray(d) for d in sample.depths]
    if representation == "pc":
        pts = fuse_point_cloud(depths, sample.Ks, sample.T_w2c, depth_scale=1.0, depth_max=depth_max,
                               voxel_size=voxel_size, device=device)
        return np.asarray(pts, np.float32), None
    volume = SparseTSDF(voxel_size, device=device)
    volume.integrate_views(depths, sample.Ks, sample.T_w2c, depth_scale=1.0, depth_max=depth_max)
    p_sdf = np.asarray(volume.to_points_sdf(), np.float32)
    return p_sdf[:, :3].copy(), p_sdf[:, 3].copy()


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


def _group_of_scene(dataset, scene: int, group: int) -> int:
    if scene not in dataset.scene_dirs:
        known = sorted(dataset.scene_dirs)
        shown = ", ".join(map(str, known[:10])) + (", ..." if len(known) > 10 else "")
        raise FuseError(f"--scene {scene}: no such scene in {dataset.split_dir} (scenes: {shown})")
    indices = [i for i, (sid, _) in enumerate(dataset.groups) if sid == scene]
    if not 0 <= group < len(indices):
        raise FuseError(f"--group {group}: scene {scene} has {len(indices)} multi-view group(s) "
                        f"(0..{len(indices) - 1})")
    return indices[group]


def _check_device(device: str) -> str:
    import warp as wp

    from . import _arrays

    try:
        device = _arrays.normalize_device(device)
    except (ValueError, TypeError) as exc:
        raise FuseError(f"--device {device}: {exc}") from None
    _arrays.init_warp()
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise FuseError(f"--device {device}: Warp sees no CUDA device")
    return device


def run(args: argparse.Namespace) -> int:
    from .data.bop import BopDataset, BopFormatError

    try:
        if args.out.suffix not in SUFFIXES:
            raise FuseError(f"--out {args.out}: the suffix must be .ply or .npz")
        if not args.out.parent.is_dir() and str(args.out.parent):
            raise FuseError(f"--out {args.out}: the folder {args.out.parent} does not exist")
        if not (np.isfinite(args.voxel_size) and args.voxel_size > 0):
            raise FuseError(f"--voxel-size must be a positive number of metres, got {args.voxel_size}")
        if not args.dataset.is_dir():
            raise FuseError(f"--dataset {args.dataset}: no such folder")
        device = _check_device(args.device)
        dataset = BopDataset(args.dataset, split=args.split, load_masks=False)
        index = _group_of_scene(dataset, args.scene, args.group)
        sample = dataset[index]
        points, phi = fuse_group(sample, args.representation, args.voxel_size, device, args.depth_max)
    except (FuseError, BopFormatError) as exc:
        print(f"sdt6d fuse: {exc}", file=sys.stderr)
        return 2
    views = ", ".join(f"{s or 'depth'}/{i:06d}" for s, i in zip(sample.sensors, sample.image_ids))
    what = "TSDF voxels" if phi is not None else "points"
    meta = {"representation": args.representation, "voxel_size": args.voxel_size, "scene_id": args.scene,
            "group": args.group, "views": views, "frame": "world, metres"}
    write_point_file(args.out, points, {"phi": phi} if phi is not None else None, meta)
    print(f"sdt6d fuse: {len(sample.depths)} views ({views}) -> {len(points)} {what} at {args.voxel_size * 1e3:g} mm "
          f"-> {args.out}")
    return 0
