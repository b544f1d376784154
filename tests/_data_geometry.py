"""Brute-force numpy geometry used as an independent reference by the data tests.

Point-to-triangle-mesh distance (Ericson's closest point on a triangle, vectorised over all
point x triangle pairs in chunks) and the generalised winding number (solid angles of the
triangles, Van Oosterom & Strackee), which is ~1 inside a closed outward mesh and ~0 outside.
"""
import numpy as np


def _closest_on_triangles(p, a, b, c):
    """Squared distances (P, T) from points p (P, 3) to triangles (T, 3) each."""
    p = p[:, None, :]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ptk,tk->pt", ap, ab), np.einsum("ptk,tk->pt", ap, ac)
    bp = p - b
    d3, d4 = np.einsum("ptk,tk->pt", bp, ab), np.einsum("ptk,tk->pt", bp, ac)
    cp = p - c
    d5, d6 = np.einsum("ptk,tk->pt", cp, ab), np.einsum("ptk,tk->pt", cp, ac)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        q = a + v[..., None] * ab + w[..., None] * ac  # interior
        # edge regions
        t_ab = d1 / (d1 - d3)
        q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + t_ab[..., None] * ab, q)
        t_ac = d2 / (d2 - d6)
        q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + t_ac[..., None] * ac, q)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0))[..., None], b + t_bc[..., None] * (c - b), q)
        # vertex regions
        q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], np.broadcast_to(a, q.shape), q)
        q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], np.broadcast_to(b, q.shape), q)
        q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], np.broadcast_to(c, q.shape), q)
    return np.einsum("ptk,ptk->pt", p - q, p - q)


def point_mesh_distance(points, vertices, faces, chunk=256):
    """Unsigned distance from each point to the mesh surface."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        d2 = _closest_on_triangles(np.asarray(points[s:s + chunk], dtype=np.float64), tri[:, 0], tri[:, 1], tri[:, 2])
        out[s:s + chunk] = np.sqrt(np.maximum(d2.min(1), 0))
    return out


def winding_number(points, vertices, faces, chunk=256):
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = np.asarray(points[s:s + chunk], dtype=np.float64)[:, None, None, :]
        r = tri[None] - p  # (P, T, 3, 3)
        n = np.linalg.norm(r, axis=-1)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        num = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        den = (n[..., 0] * n[..., 1] * n[..., 2] + np.einsum("ptk,ptk->pt", a, b) * n[..., 2]
               + np.einsum("ptk,ptk->pt", a, c) * n[..., 1] + np.einsum("ptk,ptk->pt", b, c) * n[..., 0])
        out[s:s + chunk] = 2 * np.arctan2(num, den).sum(1) / (4 * np.pi)
    return out


def penetration_depths(points, vertices, faces):
    """Depth inside the mesh (distance to its surface) for points with winding number > 0.5, else 0."""
    inside = winding_number(points, vertices, faces) > 0.5
    depth = np.zeros(len(points))
    if inside.any():
        depth[inside] = point_mesh_distance(points[inside], vertices, faces)
    return depth
