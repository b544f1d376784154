"""The fused scene of one multi-view sample as points, and the PLY / NPZ files of points
(the library half of `sdt6d fuse`; the demo's fused.ply goes through the same writer).

`fuse_group(sample, "tsdf", voxel_size)`: the sparse TSDF read-out P_sdf of every observed voxel,
the network's TSDF input (tsdf.SparseTSDF with the model's settings: truncation 8 voxels, blocks
of the surface points, all views in one integration), each voxel centre with its phi in [-1, 1].
`fuse_group(sample, "pc", voxel_size)`: the back-projected points of all views averaged per voxel
(tsdf.fuse_point_cloud). Depth is in metres (as the loaders return it).

`write_point_file(path, points, fields, meta)`: the suffix picks the format, .ply (binary
little-endian; x y z and the fields) or .npz (points (M, 3) float32, the fields and the meta
values as arrays of their names); both written atomically.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes

SUFFIXES = (".ply", ".npz")
REPRESENTATIONS = ("tsdf", "pc")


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

    if representation not in REPRESENTATIONS:
        raise ValueError(f"representation must be one of {list(REPRESENTATIONS)}, got {representation!r}")
    depths = [np.ascontiguousarray(d) for d in sample.depths]
    if representation == "pc":
        pts = fuse_point_cloud(depths, sample.Ks, sample.T_w2c, depth_scale=1.0, depth_max=depth_max,
                               voxel_size=voxel_size, device=device)
        return np.asarray(pts, np.float32), None
    volume = SparseTSDF(voxel_size, device=device)
    volume.integrate_views(depths, sample.Ks, sample.T_w2c, depth_scale=1.0, depth_max=depth_max)
    p_sdf = np.asarray(volume.to_points_sdf(), np.float32)
    return p_sdf[:, :3].copy(), p_sdf[:, 3].copy()
