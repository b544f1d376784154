"""The demo's bin scene and its cameras: an open box (a floor and four walls) holding a few
simple solids (boxes, cylinders, spheres from trimesh) on its floor, and cameras on a ring
above it looking at the bin's centre.

A plain, fast scene for the `sdt6d demo` command, the TSDF benchmark and the tests (the
synthetic generator in synth.py builds the realistic piles of industrial parts). World frame:
metres, z up, the bin's floor at z = 0 centred on the origin; extrinsics world->camera, OpenCV
camera axes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BIN_SIZE = (0.40, 0.30, 0.12)  # inner length x, width y, wall height z (metres)
WALL = 0.02  # thicker than the truncation band, so the walls' two faces do not blur into one


@dataclass
class BinScene:
    vertices: np.ndarray  # (V, 3) float64 metres
    faces: np.ndarray  # (F, 3) int64
    face_instance: np.ndarray  # (F,) int32: 0 = bin, 1.. = objects
    names: list  # name per instance id


def _place(mesh, R: np.ndarray, t) -> "object":
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    m = mesh.copy()
    m.apply_transform(T)
    return m


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def build_bin_scene(seed: int = 0, num_objects: int = 7) -> BinScene:
    """An open box with `num_objects` boxes, cylinders and spheres on its floor (no overlaps)."""
    import trimesh

    rng = np.random.default_rng(seed)
    lx, ly, h = BIN_SIZE
    parts = [
        trimesh.creation.box((lx + 2 * WALL, ly + 2 * WALL, WALL), transform=_tf((0, 0, -WALL / 2))),
        trimesh.creation.box((WALL, ly + 2 * WALL, h), transform=_tf((lx / 2 + WALL / 2, 0, h / 2))),
        trimesh.creation.box((WALL, ly + 2 * WALL, h), transform=_tf((-lx / 2 - WALL / 2, 0, h / 2))),
        trimesh.creation.box((lx, WALL, h), transform=_tf((0, ly / 2 + WALL / 2, h / 2))),
        trimesh.creation.box((lx, WALL, h), transform=_tf((0, -ly / 2 - WALL / 2, h / 2))),
    ]
    instance = [0] * len(parts)
    names = ["bin"]
    placed = []  # (x, y, radius) footprints
    kinds = ["box", "cylinder", "sphere", "lying_cylinder"]
    for k in range(num_objects):
        kind = kinds[k % len(kinds)]
        if kind == "box":
            size = rng.uniform([0.04, 0.03, 0.025], [0.08, 0.06, 0.05])
            mesh = trimesh.creation.box(size)
            R, z, radius = _rot_z(rng.uniform(0, np.pi)), size[2] / 2, 0.5 * np.hypot(size[0], size[1])
        elif kind == "cylinder":
            r, hh = rng.uniform(0.018, 0.03), rng.uniform(0.04, 0.08)
            mesh = trimesh.creation.cylinder(radius=r, height=hh, sections=48)
            R, z, radius = np.eye(3), hh / 2, r
        elif kind == "sphere":
            r = rng.uniform(0.02, 0.035)
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=r)
            R, z, radius = np.eye(3), r, r
        else:
            r, hh = rng.uniform(0.015, 0.022), rng.uniform(0.07, 0.1)
            mesh = trimesh.creation.cylinder(radius=r, height=hh, sections=48)
            R, z, radius = _rot_z(rng.uniform(0, np.pi)) @ _rot_x(np.pi / 2), r, hh / 2
        for _attempt in range(200):
            x = rng.uniform(-lx / 2 + radius + 0.005, lx / 2 - radius - 0.005)
            y = rng.uniform(-ly / 2 + radius + 0.005, ly / 2 - radius - 0.005)
            if all(np.hypot(x - px, y - py) > radius + pr + 0.004 for px, py, pr in placed):
                break
        else:
            continue
        placed.append((x, y, radius))
        parts.append(_place(mesh, R, (x, y, z)))
        instance.append(len(names))
        names.append(kind)
    vertices, faces, face_instance = [], [], []
    base = 0
    for mesh, inst in zip(parts, instance):
        vertices.append(np.asarray(mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + base)
        face_instance.append(np.full(len(mesh.faces), inst, dtype=np.int32))
        base += len(mesh.vertices)
    return BinScene(np.concatenate(vertices), np.concatenate(faces), np.concatenate(face_instance), names)


def _tf(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def ring_cameras(num_views: int, width: int, height: int, radius: float = 0.2, height_above: float = 0.62,
                 focal_scale: float = 1.0):
    """Ks (V, 3, 3) and world->camera Ts (V, 4, 4) of cameras on a ring above the bin."""
    from .render import look_at

    f = focal_scale * 0.9 * width
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    Ks, Ts = [], []
    for i in range(num_views):
        a = 2 * np.pi * i / num_views + 0.3
        eye = (radius * np.cos(a), radius * np.sin(a), height_above)
        Ks.append(K)
        Ts.append(look_at(eye, (0.0, 0.0, 0.03)))
    return np.stack(Ks), np.stack(Ts)
