"""Piles of parts in an open bin, settled without a physics engine.

Parts are dropped one at a time. Each of a few candidate poses gets a resting-like orientation (one of its stable poses on
a plane, from trimesh, tilted a little and turned about z; a share of fully random orientations
adds variety), a random xy that keeps its footprint inside the bin, and a start height above
everything placed so far. It is then lowered along -z until it just touches the bin floor or a
part below it (kernels/synth_pile.py: the smallest vertical ray distance between its surface
samples and the settled pile, and between the pile's samples and its own mesh); the candidate
that ends lowest is kept. Parts therefore
never overlap by more than what falls between surface samples, and every part rests on a support.

Everything after the class meshes are uploaded runs on the device with two launches per part and
one host read at the end; poses are model->world in metres, world z up, bin floor at z = 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .._arrays import init_warp, normalize_device
from ..kernels import synth_pile as _k
from .parts import PartLibrary


@dataclass(frozen=True)
class BinSpec:
    """Open box, metres: inner floor size (x, y), wall height above the floor, wall thickness."""

    inner_size: tuple = (0.26, 0.19)
    height: float = 0.11
    wall: float = 0.012

    def mesh(self):
        """(V, F) of the bin: a floor slab below z = 0 and four walls standing on it."""
        L, W = self.inner_size
        w, H = self.wall, self.height
        boxes = [
            ((-L / 2 - w, -W / 2 - w, -w), (L / 2 + w, W / 2 + w, 0.0)),
            ((-L / 2 - w, -W / 2 - w, 0.0), (-L / 2, W / 2 + w, H)),
            ((L / 2, -W / 2 - w, 0.0), (L / 2 + w, W / 2 + w, H)),
            ((-L / 2, -W / 2 - w, 0.0), (L / 2, -W / 2, H)),
            ((-L / 2, W / 2, 0.0), (L / 2, W / 2 + w, H)),
        ]
        V, F = [], []
        for lo, hi in boxes:
            v, f = _box(lo, hi)
            F.append(f + sum(len(x) for x in V))
            V.append(v)
        return np.concatenate(V), np.concatenate(F)


def _box(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    V = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)
    return V, F


def surface_samples(vertices, faces, count: int, rng: np.random.Generator, edge_spacing: float = 0.0015):
    """`count` points on a mesh: every vertex, points along its sharp edges (dihedral > 20 deg)
    every `edge_spacing` metres, and area-uniform points for the rest."""
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    tri = V[F]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(normals, axis=1)
    normals = normals / np.maximum(area2, 1e-30)[:, None]
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    owner = np.tile(np.arange(len(F)), 3)
    key = np.sort(edges, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner = key[order], owner[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    a, b = owner[:-1][same], owner[1:][same]
    sharp = np.einsum("ij,ij->i", normals[a], normals[b]) < np.cos(np.radians(20.0))
    sharp_edges = key[:-1][same][sharp]
    pts = [V]
    if len(sharp_edges):
        p0, p1 = V[sharp_edges[:, 0]], V[sharp_edges[:, 1]]
        n_per = np.maximum(np.ceil(np.linalg.norm(p1 - p0, axis=1) / edge_spacing).astype(int), 1)
        idx = np.repeat(np.arange(len(sharp_edges)), n_per)
        frac = (np.arange(n_per.sum()) - np.repeat(np.cumsum(n_per) - n_per, n_per) + 0.5) / np.repeat(n_per, n_per)
        pts.append(p0[idx] + (p1[idx] - p0[idx]) * frac[:, None])
    fixed = np.concatenate(pts)
    if len(fixed) >= count:
        keep = np.concatenate([np.arange(len(V)), len(V) + rng.permutation(len(fixed) - len(V))])[:count]
        if len(V) > count:
            keep = rng.permutation(len(V))[:count]
        return fixed[np.sort(keep)]
    extra = count - len(fixed)
    face = rng.choice(len(F), size=extra, p=area2 / area2.sum())
    u, v = rng.random(extra), rng.random(extra)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    area_pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return np.concatenate([fixed, area_pts])


def _random_rotations(rng, n):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix() if n else np.zeros((0, 3, 3))


def _axis_angle(axes, angles):
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    K = np.zeros((len(axes), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K = K - np.transpose(K, (0, 2, 1))
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


@dataclass
class Pile:
    """A settled pile: per part its library class index, BOP obj_id and model->world pose (m)."""

    class_index: np.ndarray
    obj_ids: np.ndarray
    poses_m2w: np.ndarray


class PileBuilder:
    """Drops parts of a `PartLibrary` into a bin on one device; reusable for many piles.

    samples_per_part: surface samples per part used for contact (vertices and sharp edges first).
    random_orientation_share: fraction of parts given uniformly random orientations (for all of
        their candidates) instead of tilted stable poses.
    heap_share: fraction of parts dropped at a normally distributed xy around the bin centre
        (the rest uniformly over the floor), so that piles heap up.
    candidates: poses tried per part in the same launch; the one that ends lowest is kept, the
        way a poured part rolls into a gap rather than balancing on top of the heap.
    """

    def __init__(self, library: PartLibrary | None = None, bin_spec: BinSpec = BinSpec(), device: str = "cpu",
                 samples_per_part: int = 2048, random_orientation_share: float = 0.15, max_tilt_deg: float = 12.0,
                 heap_share: float = 0.5, candidates: int = 6):
        init_warp()
        self.device = normalize_device(device)
        self.library = library if library is not None else PartLibrary()
        self.bin_spec = bin_spec
        self.samples_per_part = int(samples_per_part)
        self.random_orientation_share = float(random_orientation_share)
        self.max_tilt = np.radians(max_tilt_deg)
        self.heap_share = float(heap_share)
        if int(candidates) < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        self.candidates = int(candidates)
        rng = np.random.default_rng(12345)  # fixed: the contact samples are part of the library
        self._points, self._indices, self._meshes, self._samples = [], [], [], []
        self._hulls, self._radii, self._stable = [], [], []
        from scipy.spatial import ConvexHull
        import trimesh

        for part in self.library:
            pts = wp.array(part.vertices.astype(np.float32), dtype=wp.vec3, device=self.device)
            idx = wp.array(part.faces.astype(np.int32).reshape(-1), dtype=wp.int32, device=self.device)
            self._points.append(pts)
            self._indices.append(idx)
            self._meshes.append(wp.Mesh(points=pts, indices=idx))
            s = surface_samples(part.vertices, part.faces, self.samples_per_part, rng)
            self._samples.append(wp.array(s.astype(np.float32), dtype=wp.vec3, device=self.device))
            self._hulls.append(part.vertices[ConvexHull(part.vertices).vertices])
            self._radii.append(float(np.linalg.norm(part.vertices, axis=1).max()) * 1.001 + 1e-5)
            transforms, probs = trimesh.poses.compute_stable_poses(trimesh.Trimesh(part.vertices, part.faces, process=False))
            probs = np.asarray(probs, dtype=np.float64)
            keep = probs > 1e-3
            self._stable.append((np.asarray(transforms)[keep][:, :3, :3], probs[keep] / probs[keep].sum()))
        bv, bf = bin_spec.mesh()
        self._bin_points = wp.array(bv.astype(np.float32), dtype=wp.vec3, device=self.device)
        self._bin_indices = wp.array(bf.astype(np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        self.bin_mesh = wp.Mesh(points=self._bin_points, indices=self._bin_indices)
        self.bin_vertices, self.bin_faces = bv, bf

    def class_mesh(self, k: int) -> wp.Mesh:
        return self._meshes[k]

    def _orientations(self, rng, class_index, candidates: int = 1):
        """Rotations of the candidates (`candidates` in a row per part). Whether a part gets random
        orientations is drawn per part, for all its candidates: drawn per candidate, the random
        ones nearly always ended higher than a flat one beside them and were never kept."""
        n = len(class_index)
        R = np.empty((n, 3, 3))
        random = np.repeat(rng.random(n // candidates) < self.random_orientation_share, candidates)
        R[random] = _random_rotations(rng, int(random.sum()))
        yaw = rng.uniform(0, 2 * np.pi, n)
        tilt_axis = np.c_[rng.normal(size=(n, 2)), np.zeros(n)]
        tilt = rng.uniform(0, self.max_tilt, n)
        Rz = _axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), yaw)
        Rt = _axis_angle(tilt_axis, tilt)
        for i in np.nonzero(~random)[0]:
            stable_R, probs = self._stable[class_index[i]]
            R[i] = Rz[i] @ Rt[i] @ stable_R[rng.choice(len(probs), p=probs)]
        return R

    def build(self, num_parts: int, rng: np.random.Generator, class_index=None) -> Pile:
        """Drop `num_parts` parts (classes uniform at random unless given) and return the pile."""
        n = int(num_parts)
        if n < 1:
            raise ValueError(f"num_parts must be >= 1, got {num_parts}")
        if class_index is None:
            class_index = rng.integers(0, len(self.library), size=n)
        class_index = np.asarray(class_index, dtype=np.int64)
        if class_index.shape != (n,) or class_index.min() < 0 or class_index.max() >= len(self.library):
            raise ValueError(f"class_index must be {n} indices into the library of {len(self.library)} parts")
        K = self.candidates
        cand_class = np.repeat(class_index, K)
        R = self._orientations(rng, cand_class, K)
        L, W = self.bin_spec.inner_size
        margin = 1e-4
        t = np.empty((n * K, 3))
        height = self.bin_spec.height
        for i in range(n):
            for j in range(i * K, (i + 1) * K):
                hull = self._hulls[cand_class[j]] @ R[j].T
                lo, hi = hull.min(0), hull.max(0)
                x_range = (-L / 2 - lo[0] + margin, L / 2 - hi[0] - margin)
                y_range = (-W / 2 - lo[1] + margin, W / 2 - hi[1] - margin)
                if x_range[0] > x_range[1] or y_range[0] > y_range[1]:
                    name = self.library.parts[cand_class[j]].name
                    raise ValueError(f"part {name!r} does not fit the bin's inner size {self.bin_spec.inner_size}")
                if rng.random() < self.heap_share:
                    # heaped: parts poured near the middle pile up on each other
                    t[j, 0] = np.clip(rng.normal(0.0, 0.18 * L), *x_range)
                    t[j, 1] = np.clip(rng.normal(0.0, 0.18 * W), *y_range)
                else:
                    t[j, 0] = rng.uniform(*x_range)
                    t[j, 1] = rng.uniform(*y_range)
                t[j, 2] = height + 0.01 - lo[2]
            height += 2 * self._radii[class_index[i]]
        max_drop = t[:, 2].reshape(n, K).max(1) + 1.0

        S = self.samples_per_part
        dev = self.device
        settled_mesh = wp.zeros(n, dtype=wp.uint64, device=dev)
        settled_R = wp.zeros(n, dtype=wp.mat33, device=dev)
        settled_t = wp.zeros(n, dtype=wp.vec3, device=dev)
        settled_radius = wp.zeros(n, dtype=wp.float32, device=dev)
        settled_points = wp.zeros(n * S, dtype=wp.vec3, device=dev)
        cand_R = wp.array(R.astype(np.float32), dtype=wp.mat33, device=dev)
        cand_t = wp.array(t.astype(np.float32), dtype=wp.vec3, device=dev)
        drop = wp.array(np.repeat(max_drop, K).astype(np.float32), dtype=wp.float32, device=dev)
        for i in range(n):
            k = int(class_index[i])
            part = [self._meshes[k].id, self._radii[k], self._samples[k],
                    cand_R[i * K:(i + 1) * K], cand_t[i * K:(i + 1) * K]]
            drops = drop[i * K:(i + 1) * K]
            wp.launch(_k.drop_distance, dim=K * (S + i * S), device=dev,
                      inputs=part + [i, settled_mesh, settled_R, settled_t, settled_radius, settled_points, i * S,
                                     self.bin_mesh.id, float(max_drop[i])],
                      outputs=[drops])
            wp.launch(_k.place_part, dim=S, device=dev, inputs=part + [drops, i],
                      outputs=[settled_mesh, settled_R, settled_t, settled_radius, settled_points])
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, :3] = settled_R.numpy()
        poses[:, :3, 3] = settled_t.numpy()
        obj_ids = np.array([self.library.parts[k].obj_id for k in class_index], dtype=np.int64)
        return Pile(class_index, obj_ids, poses)
