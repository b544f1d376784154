"""Procedural industrial parts for synthetic bin picking, with their true symmetries.

Every part is a closed, outward-oriented triangle mesh built from a few exact constructions, so
no boolean or triangulation library is needed:

* plates: a set of grid cells, each either a grid of small squares or a square around a round
  hole (triangulated as a polar strip between the square and the hole), extruded to a thickness;
  cells share their subdivided sides, so the union is conforming. Brackets are plates, and
  the angle bracket is a plate bent through 90 degrees about a line, the way sheet metal is.
* annuli (hex nut, gear): a star-shaped outer outline and a round bore sampled at the same
  polar angles, extruded.
* solids of revolution (flanged fitting) and tubes swept along a path (U-bolt, hollow elbow).

Each part is built in a construction frame where its symmetries are simple, then moved so that
its bounding-box centre is the model origin (the BOP habit); the symmetries are conjugated
accordingly. `PartLibrary.models_info()` gives BOP models_info.json entries in millimetres
(diameter, min_x/y/z, size_x/y/z, symmetries_discrete as row-major 4x4 with t in mm,
symmetries_continuous as {axis, offset mm}); meshes themselves are kept in metres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .sample import m_to_mm
from .symmetry import rotation_about_axis


@dataclass
class Part:
    """A closed triangle mesh in metres (model frame) with its symmetries.

    symmetries_discrete: list of (4, 4) transforms in metres, identity excluded (as in BOP).
    symmetries_continuous: list of (axis (3,), offset (3,) metres).
    """

    name: str
    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    symmetries_discrete: list = field(default_factory=list)
    symmetries_continuous: list = field(default_factory=list)

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices, metres (attained on the convex hull)."""
        from scipy.spatial import ConvexHull

        hull = self.vertices[ConvexHull(self.vertices).vertices]
        d = np.linalg.norm(hull[:, None, :] - hull[None, :, :], axis=-1)
        return float(d.max())

    def model_info(self) -> dict:
        """The BOP models_info.json entry, in millimetres."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        info = {
            "diameter": float(m_to_mm(self.diameter)),
            "min_x": float(m_to_mm(lo[0])), "min_y": float(m_to_mm(lo[1])), "min_z": float(m_to_mm(lo[2])),
            "size_x": float(m_to_mm(hi[0] - lo[0])), "size_y": float(m_to_mm(hi[1] - lo[1])),
            "size_z": float(m_to_mm(hi[2] - lo[2])),
        }
        if self.symmetries_discrete:
            out = []
            for T in self.symmetries_discrete:
                M = np.array(T, dtype=np.float64)
                M[:3, 3] = m_to_mm(M[:3, 3])
                out.append(M.reshape(-1).tolist())
            info["symmetries_discrete"] = out
        if self.symmetries_continuous:
            info["symmetries_continuous"] = [
                {"axis": np.asarray(a, dtype=float).tolist(), "offset": m_to_mm(o).tolist()}
                for a, o in self.symmetries_continuous]
        return info


# --- elementary constructions -----------------------------------------------------------------

def _rigid(R, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rotation_about_line(axis, point, angle) -> np.ndarray:
    """Rotation by `angle` about the line through `point` along `axis` (x -> R (x - p) + p)."""
    R = rotation_about_axis(angle, axis)
    p = np.asarray(point, dtype=np.float64)
    return _rigid(R, p - R @ p)


def _annulus_strip(outer: np.ndarray, inner: np.ndarray):
    """Triangles between two closed CCW loops of equal length whose points pair up radially."""
    n = len(outer)
    tris = []
    for k in range(n):
        k1 = (k + 1) % n
        tris.append((("o", k), ("o", k1), ("i", k1)))
        tris.append((("o", k), ("i", k1), ("i", k)))
    return tris


class _Planar:
    """A 2-D triangulation being assembled, with exact de-duplication of shared lattice points."""

    def __init__(self):
        self.points: list = []
        self.keys: dict = {}
        self.tris: list = []

    def point(self, xy, key=None) -> int:
        if key is not None and key in self.keys:
            return self.keys[key]
        self.points.append((float(xy[0]), float(xy[1])))
        idx = len(self.points) - 1
        if key is not None:
            self.keys[key] = idx
        return idx

    def arrays(self):
        return np.array(self.points, dtype=np.float64), np.array(self.tris, dtype=np.int64)


def _plate_2d(xs, ys, cells, holes: dict, n_sub: int):
    """Conforming triangulation of the union of grid cells (i, j) spanning [xs[i], xs[i+1]] x
    [ys[j], ys[j+1]]; `holes` maps a cell to the radius of a round hole at its centre.

    Cell sides are split into n_sub segments on a shared lattice (lattice keys make neighbouring
    cells reuse the same points); plain cells are n_sub x n_sub squares, holed cells a polar strip.
    """
    P = _Planar()

    def lattice(i, j, a, b):
        gi, gj = i * n_sub + a, j * n_sub + b
        x = xs[i] + (xs[i + 1] - xs[i]) * a / n_sub
        y = ys[j] + (ys[j + 1] - ys[j]) * b / n_sub
        return P.point((x, y), key=(gi, gj))

    for (i, j) in cells:
        if (i, j) in holes:
            # CCW loop around the cell boundary, starting at its lower-left corner
            loop = ([(a, 0) for a in range(n_sub)] + [(n_sub, b) for b in range(n_sub)]
                    + [(n_sub - a, n_sub) for a in range(n_sub)] + [(0, n_sub - b) for b in range(n_sub)])
            outer = [lattice(i, j, a, b) for a, b in loop]
            cx, cy = 0.5 * (xs[i] + xs[i + 1]), 0.5 * (ys[j] + ys[j + 1])
            r = holes[(i, j)]
            inner = []
            for idx in outer:
                px, py = P.points[idx]
                ang = math.atan2(py - cy, px - cx)
                inner.append(P.point((cx + r * math.cos(ang), cy + r * math.sin(ang))))
            lut = {"o": outer, "i": inner}
            for tri in _annulus_strip(outer, inner):
                P.tris.append(tuple(lut[s][k] for s, k in tri))
        else:
            for a in range(n_sub):
                for b in range(n_sub):
                    p00, p10 = lattice(i, j, a, b), lattice(i, j, a + 1, b)
                    p11, p01 = lattice(i, j, a + 1, b + 1), lattice(i, j, a, b + 1)
                    P.tris.append((p00, p10, p11))
                    P.tris.append((p00, p11, p01))
    return P.arrays()


def _extrude(points2d: np.ndarray, tris: np.ndarray, z0: float, z1: float):
    """Closed prism over a CCW 2-D triangulation: caps at z0 (down) and z1 (up), side walls on
    the boundary edges (edges used by one triangle; the interior lies to their left)."""
    n = len(points2d)
    V = np.concatenate([np.c_[points2d, np.full(n, z0)], np.c_[points2d, np.full(n, z1)]])
    faces = [tris[:, ::-1], tris + n]
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    und = np.sort(edges, axis=1)
    _, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inv.reshape(-1)] == 1]
    a, b = boundary[:, 0], boundary[:, 1]
    faces.append(np.stack([a, b, b + n], 1))
    faces.append(np.stack([a, b + n, a + n], 1))
    return V, np.concatenate(faces)


def _star_annulus(outer_xy: np.ndarray, bore_radius: float, height: float):
    """Extruded region between a star-shaped CCW outline (about the origin) and a round bore."""
    ang = np.arctan2(outer_xy[:, 1], outer_xy[:, 0])
    inner = np.c_[bore_radius * np.cos(ang), bore_radius * np.sin(ang)]
    pts = np.concatenate([outer_xy, inner])
    n = len(outer_xy)
    tris = []
    for k in range(n):
        k1 = (k + 1) % n
        tris.append((k, k1, n + k1))
        tris.append((k, n + k1, n + k))
    return _extrude(pts, np.array(tris), 0.0, height)


def _revolve(profile_rz: np.ndarray, segments: int):
    """Solid of revolution about z of a closed profile polygon in the (r, z) half-plane, r > 0."""
    m = len(profile_rz)
    ang = 2 * np.pi * np.arange(segments) / segments
    r, z = profile_rz[:, 0], profile_rz[:, 1]
    V = np.stack([r[None, :] * np.cos(ang)[:, None], r[None, :] * np.sin(ang)[:, None],
                  np.broadcast_to(z, (segments, m))], -1).reshape(-1, 3)
    faces = []
    for s in range(segments):
        s1 = (s + 1) % segments
        for k in range(m):
            k1 = (k + 1) % m
            a, b, c, d = s * m + k, s * m + k1, s1 * m + k1, s1 * m + k
            faces.append((a, b, c))
            faces.append((a, c, d))
    return V, np.array(faces)


def _frames_along(path: np.ndarray):
    """Tangents and parallel-transported normals along a polyline."""
    seg = np.diff(path, axis=0)
    tang = np.empty_like(path)
    tang[0], tang[-1] = seg[0], seg[-1]
    tang[1:-1] = seg[:-1] / np.linalg.norm(seg[:-1], axis=1, keepdims=True) + seg[1:] / np.linalg.norm(seg[1:], axis=1, keepdims=True)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.empty_like(path)
    n = ref - tang[0] * (ref @ tang[0])
    normal[0] = n / np.linalg.norm(n)
    for k in range(1, len(path)):
        n = normal[k - 1] - tang[k] * (normal[k - 1] @ tang[k])
        normal[k] = n / np.linalg.norm(n)
    return tang, normal, np.cross(tang, normal)


def _tube(path: np.ndarray, radius: float, inner_radius: float, sides: int):
    """Closed tube swept along `path`: a solid rod (inner_radius 0, end discs) or a hollow pipe
    (inner wall and annular ends)."""
    tang, nrm, bin_ = _frames_along(path)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.cos(ang)[None, :, None] * nrm[:, None, :] + np.sin(ang)[None, :, None] * bin_[:, None, :]
    L = len(path)
    outer = (path[:, None, :] + radius * ring).reshape(-1, 3)
    faces = []

    def wall(base, flip):
        for k in range(L - 1):
            for s in range(sides):
                s1 = (s + 1) % sides
                a, b = base + k * sides + s, base + k * sides + s1
                c, d = base + (k + 1) * sides + s1, base + (k + 1) * sides + s
                faces.extend([(a, b, c), (a, c, d)] if not flip else [(a, c, b), (a, d, c)])

    wall(0, False)
    if inner_radius > 0:
        inner = (path[:, None, :] + inner_radius * ring).reshape(-1, 3)
        V = np.concatenate([outer, inner])
        wall(L * sides, True)
        for end, flip in ((0, True), (L - 1, False)):
            for s in range(sides):
                s1 = (s + 1) % sides
                o0, o1 = end * sides + s, end * sides + s1
                i0, i1 = L * sides + o0, L * sides + o1
                faces.extend([(o0, o1, i1), (o0, i1, i0)] if not flip else [(o0, i1, o1), (o0, i0, i1)])
    else:
        centres = np.stack([path[0], path[-1]])
        V = np.concatenate([outer, centres])
        c0, c1 = L * sides, L * sides + 1
        for s in range(sides):
            s1 = (s + 1) % sides
            faces.append((c0, s1, s))
            faces.append((c1, (L - 1) * sides + s, (L - 1) * sides + s1))
    return V, np.array(faces)


def _bend_about_y(V: np.ndarray, x_bend: float, inner_radius: float, thickness: float, angle: float):
    """Bend a plate lying in z in [0, thickness] upwards about a line parallel to y at x_bend.

    The top face becomes the inside of the bend (radius inner_radius); the mid-surface keeps its
    length, so the plate's x beyond x_bend maps to arc length along it. Continuous and one-to-one:
    a closed mesh stays closed.
    """
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    s = x - x_bend
    r_mid = inner_radius + 0.5 * thickness
    centre_z = inner_radius + thickness
    r = centre_z - z
    phi = np.clip(s / r_mid, 0.0, angle)
    extra = np.maximum(s - angle * r_mid, 0.0)
    nx = x_bend + r * np.sin(phi) + extra * math.cos(angle)
    nz = centre_z - r * np.cos(phi) + extra * math.sin(angle)
    out = np.where((s > 0)[:, None], np.stack([nx, y, nz], 1), V)
    return out


def _orient_outward(V, F):
    """Flip all faces if the signed volume is negative (the constructions are consistently wound)."""
    tri = V[F]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    return F[:, ::-1].copy() if vol < 0 else F


def _finish(name, obj_id, V, F, sym_discrete, sym_continuous):
    """Centre at the bounding-box centre and conjugate the symmetries into that frame."""
    F = _orient_outward(V, F)
    c = 0.5 * (V.min(0) + V.max(0))
    shift_in, shift_out = _rigid(np.eye(3), c), _rigid(np.eye(3), -c)
    discrete = [shift_out @ S @ shift_in for S in sym_discrete]
    continuous = [(np.asarray(a, dtype=float) / np.linalg.norm(a), np.asarray(o, dtype=float) - c) for a, o in sym_continuous]
    return Part(name, obj_id, (V - c).astype(np.float64), F.astype(np.int64), discrete, continuous)


def _cyclic_with_flip(n: int, flip_axis, centre):
    """The 2n-element group of an n-fold prism about z through `centre` (identity excluded)."""
    out = [_rotation_about_line([0, 0, 1], centre, 2 * np.pi * k / n) for k in range(1, n)]
    flip = _rotation_about_line(flip_axis, centre, np.pi)
    out += [_rotation_about_line([0, 0, 1], centre, 2 * np.pi * k / n) @ flip for k in range(n)]
    return out


# --- the parts --------------------------------------------------------------------------------

def angle_bracket(obj_id=1, width=0.022, flange=0.034, thickness=0.003, hole_radius=0.0042, bend_radius=0.003):
    """Sheet-metal L bracket: two equal flanges with a round hole each, 90 degree bend."""
    arc = 0.5 * np.pi * (bend_radius + 0.5 * thickness)
    hole_cell = width
    plain = flange - hole_cell
    xs = np.cumsum([0.0, hole_cell, plain, arc, plain, hole_cell])
    ys = np.array([-0.5 * width, 0.5 * width])
    cells = [(i, 0) for i in range(5)]
    pts, tris = _plate_2d(xs, ys, cells, {(0, 0): hole_radius, (4, 0): hole_radius}, n_sub=8)
    V, F = _extrude(pts, tris, 0.0, thickness)
    x_bend = xs[2]
    V = _bend_about_y(V, x_bend, bend_radius, thickness, 0.5 * np.pi)
    centre = np.array([x_bend, 0.0, bend_radius + thickness])
    sym = [_rotation_about_line([-1.0, 0.0, 1.0], centre, np.pi)]
    return _finish("angle_bracket", obj_id, V, F, sym, [])


def corner_bracket(obj_id=2, cell=0.016, thickness=0.003, hole_radius=0.0035):
    """Flat L-shaped corner brace with three holes."""
    xs = ys = cell * np.arange(4)
    cells = [(0, 0), (1, 0), (2, 0), (0, 1), (0, 2)]
    holes = {(0, 0): hole_radius, (2, 0): hole_radius, (0, 2): hole_radius}
    pts, tris = _plate_2d(xs, ys, cells, holes, n_sub=6)
    V, F = _extrude(pts, tris, 0.0, thickness)
    sym = [_rotation_about_line([1.0, 1.0, 0.0], [0.0, 0.0, 0.5 * thickness], np.pi)]
    return _finish("corner_bracket", obj_id, V, F, sym, [])


def thin_t_bracket(obj_id=3, cell=0.016, thickness=0.0018, hole_radius=0.0032):
    """Thin flat T-shaped plate (1.8 mm, like IPD's T-bracket) with three holes."""
    xs = ys = cell * np.arange(4)
    cells = [(0, 2), (1, 2), (2, 2), (1, 1), (1, 0)]
    holes = {(0, 2): hole_radius, (2, 2): hole_radius, (1, 0): hole_radius}
    pts, tris = _plate_2d(xs, ys, cells, holes, n_sub=6)
    V, F = _extrude(pts, tris, 0.0, thickness)
    sym = [_rotation_about_line([0.0, 1.0, 0.0], [1.5 * cell, 0.0, 0.5 * thickness], np.pi)]
    return _finish("thin_t_bracket", obj_id, V, F, sym, [])


def hex_nut(obj_id=4, across_flats=0.024, height=0.011, bore_radius=0.0062, per_side=4):
    """Hexagon nut: 6-fold prism with a round bore (12 proper symmetries)."""
    R = across_flats / math.sqrt(3.0)  # corner radius
    corners = [R * np.array([math.cos(np.pi / 3 * k), math.sin(np.pi / 3 * k)]) for k in range(6)]
    outline = [corners[k] + (corners[(k + 1) % 6] - corners[k]) * s / per_side for k in range(6) for s in range(per_side)]
    V, F = _star_annulus(np.array(outline), bore_radius, height)
    sym = _cyclic_with_flip(6, [1.0, 0.0, 0.0], [0.0, 0.0, 0.5 * height])
    return _finish("hex_nut", obj_id, V, F, sym, [])


def spur_gear(obj_id=5, teeth=12, root_radius=0.022, tip_radius=0.027, bore_radius=0.007, width=0.008):
    """Spur gear with trapezoidal teeth and a bore (2 * teeth proper symmetries)."""
    fractions = [0.0, 0.075, 0.15, 0.35, 0.5, 0.65, 0.85, 0.925]
    radii = [root_radius, root_radius, root_radius, tip_radius, tip_radius, tip_radius, root_radius, root_radius]
    outline = []
    for k in range(teeth):
        for f, r in zip(fractions, radii):
            a = 2 * np.pi * (k + f) / teeth
            outline.append((r * math.cos(a), r * math.sin(a)))
    V, F = _star_annulus(np.array(outline), bore_radius, width)
    sym = _cyclic_with_flip(teeth, [1.0, 0.0, 0.0], [0.0, 0.0, 0.5 * width])
    return _finish("spur_gear", obj_id, V, F, sym, [])


def u_bolt(obj_id=6, half_span=0.016, leg=0.034, rod_radius=0.003, sides=16, arc_steps=18):
    """U-bolt: a round rod bent into a U (one proper symmetry: half turn about its axis)."""
    legs = np.linspace(-leg, 0.0, 8)
    left = np.stack([np.full_like(legs, -half_span), np.zeros_like(legs), legs], 1)
    phi = np.linspace(np.pi, 0.0, arc_steps + 1)[1:-1]
    arc = np.stack([half_span * np.cos(phi), np.zeros_like(phi), half_span * np.sin(phi)], 1)
    right = left[::-1] * np.array([-1.0, 1.0, 1.0])
    V, F = _tube(np.concatenate([left, arc, right]), rod_radius, 0.0, sides)
    sym = [_rotation_about_line([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], np.pi)]
    return _finish("u_bolt", obj_id, V, F, sym, [])


def elbow_fitting(obj_id=7, bend_radius=0.022, straight=0.008, outer_radius=0.009, inner_radius=0.0068, sides=24):
    """90 degree pipe elbow with short straight ends (half turn about its bisector)."""
    phi = np.linspace(-0.5 * np.pi, 0.0, 13)
    arc = np.stack([bend_radius * np.cos(phi), bend_radius * np.sin(phi), np.zeros_like(phi)], 1)
    s = np.linspace(1.0, 0.0, 4)[:-1]
    start = np.stack([-straight * s, np.full_like(s, -bend_radius), np.zeros_like(s)], 1)
    end = np.stack([np.full_like(s, bend_radius), straight * s[::-1], np.zeros_like(s)], 1)
    path = np.concatenate([start, arc, end])
    V, F = _tube(path, outer_radius, inner_radius, sides)
    sym = [_rotation_about_line([1.0, -1.0, 0.0], [0.0, 0.0, 0.0], np.pi)]
    return _finish("elbow_fitting", obj_id, V, F, sym, [])


def flanged_fitting(obj_id=8, bore=0.008, pipe=0.0115, flange=0.021, flange_height=0.005, height=0.032,
                    collar=0.0135, collar_height=0.004, segments=48):
    """Pipe fitting with a flange and a collar: a solid of revolution (continuous symmetry)."""
    profile = np.array([
        (bore, 0.0), (flange, 0.0), (flange, flange_height), (pipe, flange_height),
        (pipe, height - collar_height), (collar, height - collar_height), (collar, height), (bore, height),
    ])
    V, F = _revolve(profile, segments)
    return _finish("flanged_fitting", obj_id, V, F, [], [([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])])


PART_BUILDERS = [angle_bracket, corner_bracket, thin_t_bracket, hex_nut, spur_gear, u_bolt, elbow_fitting, flanged_fitting]
PART_NAMES = tuple(b.__name__ for b in PART_BUILDERS)  # the names configs and `sdt6d synth --parts` use


class PartLibrary:
    """The procedural parts, object ids 1..8 in the order of PART_BUILDERS. Deterministic."""

    def __init__(self, names=None):
        builders = PART_BUILDERS
        if names is not None:
            known = {b.__name__: b for b in PART_BUILDERS}
            unknown = [n for n in names if n not in known]
            if unknown:
                raise ValueError(f"unknown part names {unknown}; known: {sorted(known)}")
            builders = [known[n] for n in names]
        self.parts = [b(obj_id=PART_BUILDERS.index(b) + 1) for b in builders]
        self.by_id = {p.obj_id: p for p in self.parts}

    def __len__(self):
        return len(self.parts)

    def __iter__(self):
        return iter(self.parts)

    @property
    def obj_ids(self) -> list:
        return [p.obj_id for p in self.parts]

    def models_info(self) -> dict:
        """{str(obj_id): models_info entry in mm}, as BOP's models_info.json."""
        return {str(p.obj_id): p.model_info() for p in self.parts}
