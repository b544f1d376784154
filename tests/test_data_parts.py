"""Procedural parts: closed outward meshes, declared symmetries that really map each part onto
itself (measured by brute-force surface distance), BOP models_info fields."""
import numpy as np
import pytest

from _data_geometry import point_mesh_distance
from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.pile import surface_samples
from sdt6d_warp.data.symmetry import symmetry_transformations

LIB = PartLibrary()


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.mark.parametrize("part", LIB.parts, ids=lambda p: p.name)
def test_part_is_closed_and_outward(part):
    F = part.faces
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    # every directed edge appears once and its reverse once: closed and consistently wound
    keys = {tuple(e) for e in directed.tolist()}
    assert len(keys) == len(directed)
    assert all((b, a) in keys for a, b in keys)
    tri = part.vertices[F]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume > 0
    np.testing.assert_allclose(0.5 * (part.vertices.min(0) + part.vertices.max(0)), 0, atol=1e-12)


@pytest.mark.parametrize("part", LIB.parts, ids=lambda p: p.name)
def test_symmetries_map_the_surface_onto_itself(part):
    rng = np.random.default_rng(0)
    pts = surface_samples(part.vertices, part.faces, 600, rng)
    # the tolerance covers the polygonal approximation of round features (bores, tubes)
    tol = 2e-4
    transforms = list(part.symmetries_discrete)
    for axis, offset in part.symmetries_continuous:
        for ang in (0.3, 1.7, 2.9):
            T = np.eye(4)
            T[:3, :3] = _rot(axis, ang)
            T[:3, 3] = offset - T[:3, :3] @ offset
            transforms.append(T)
    assert transforms, "every library part has at least one symmetry"
    for T in transforms:
        moved = pts @ T[:3, :3].T + T[:3, 3]
        assert point_mesh_distance(moved, part.vertices, part.faces).max() < tol
    # a rotation that is no symmetry moves the surface visibly: the check above can fail
    R = _rot([0.3, 1.0, 0.2], 0.6)
    assert point_mesh_distance(pts @ R.T, part.vertices, part.faces).max() > 2e-3


def test_models_info_in_mm_and_symmetry_set_sizes():
    info = LIB.models_info()
    assert sorted(int(k) for k in info) == LIB.obj_ids
    for p in LIB:
        e = info[str(p.obj_id)]
        ext = (p.vertices.max(0) - p.vertices.min(0)) * 1000
        np.testing.assert_allclose([e["size_x"], e["size_y"], e["size_z"]], ext, rtol=1e-12)
        d = np.linalg.norm(p.vertices[:, None] - p.vertices[None], axis=-1).max() * 1000
        assert e["diameter"] == pytest.approx(d, rel=1e-9)
    by_name = {p.name: info[str(p.obj_id)] for p in LIB}
    assert len(symmetry_transformations(by_name["hex_nut"])) == 12
    assert len(symmetry_transformations(by_name["spur_gear"])) == 24
    assert len(symmetry_transformations(by_name["angle_bracket"])) == 2
    assert len(symmetry_transformations(by_name["flanged_fitting"])) == 315
    # rotations copied, translations converted to mm (here about zero: the bounding-box centre
    # lies on every symmetry axis of these parts)
    for p in LIB:
        for T, flat in zip(p.symmetries_discrete, info[str(p.obj_id)].get("symmetries_discrete", [])):
            M = np.array(flat).reshape(4, 4)
            np.testing.assert_allclose(M[:3, :3], T[:3, :3], atol=1e-15)
            np.testing.assert_allclose(M[:3, 3], 1000 * T[:3, 3], atol=1e-9)
