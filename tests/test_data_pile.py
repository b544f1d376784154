"""Bin piles: measured (not assumed) contact quality with an independent numpy reference."""
import numpy as np

from _data_geometry import penetration_depths, point_mesh_distance
from sdt6d_warp.data.pile import BinSpec, PileBuilder, surface_samples


def _world_meshes(builder, pile):
    out = []
    for k, T in zip(pile.class_index, pile.poses_m2w):
        p = builder.library.parts[k]
        out.append((p.vertices @ T[:3, :3].T + T[:3, 3], p.faces))
    return out


def test_pile_has_no_interpenetration_and_every_part_rests(device):
    spec = BinSpec(inner_size=(0.12, 0.1), height=0.08)
    builder = PileBuilder(bin_spec=spec, device=device, samples_per_part=1024)
    pile = builder.build(9, np.random.default_rng(7))
    meshes = _world_meshes(builder, pile)
    rng = np.random.default_rng(1)
    L, W = spec.inner_size
    worst_pen, worst_gap, contacts = 0.0, 0.0, 0
    for i, (V, F) in enumerate(meshes):
        # independent dense samples (different seed and spacing from the contact samples)
        s = surface_samples(V, F, 1200, rng, edge_spacing=0.0008)
        assert s[:, 2].min() > -5e-4  # not inside the floor slab
        assert (np.abs(s[:, 0]) < L / 2 + 5e-4).all() and (np.abs(s[:, 1]) < W / 2 + 5e-4).all()
        gap = s[:, 2].min()  # distance to the floor
        for j, (V2, F2) in enumerate(meshes):
            if j == i:
                continue
            lo, hi = V2.min(0) - 0.002, V2.max(0) + 0.002
            near = np.all((s >= lo) & (s <= hi), axis=1)
            if not near.any():
                continue
            worst_pen = max(worst_pen, penetration_depths(s[near], V2, F2).max())
            gap = min(gap, point_mesh_distance(s[near], V2, F2).min())
        contacts += gap < 1e-3 and s[:, 2].min() > 1e-3  # rests on another part, not the floor
        worst_gap = max(worst_gap, gap)
    assert worst_pen < 5e-4, f"a part lies {worst_pen * 1e3:.3f} mm inside another"
    assert worst_gap < 1e-3, f"a part is {worst_gap * 1e3:.3f} mm from any support"
    assert contacts >= 1  # the small bin forces stacking: the pile test covers part-on-part


def test_pile_is_deterministic(device):
    builder = PileBuilder(device=device, samples_per_part=512)
    a = builder.build(6, np.random.default_rng(3))
    b = builder.build(6, np.random.default_rng(3))
    np.testing.assert_array_equal(a.poses_m2w, b.poses_m2w)
    np.testing.assert_array_equal(a.obj_ids, b.obj_ids)
    c = builder.build(6, np.random.default_rng(4))
    assert not np.array_equal(a.poses_m2w, c.poses_m2w)


def _tilt_from_stable_deg(part, R):
    """Degrees between world up (in the model frame) and the nearest up of the part's stable
    poses on a plane, from trimesh directly (the reference the builder's poses are drawn from)."""
    import trimesh

    transforms, _ = trimesh.poses.compute_stable_poses(trimesh.Trimesh(part.vertices, part.faces, process=False))
    ups = np.asarray(transforms)[:, 2, :3]  # each stable pose's up in the model frame: S^T z
    up = R.T @ np.array([0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(ups @ up, -1, 1))).min()


def test_random_orientation_share_is_the_share_of_kept_parts():
    # half the parts get random orientations for all their candidates: about half end up far from
    # any resting pose. (Drawn per candidate, the random candidates lost to the flat ones beside
    # them and almost no kept part was random.)
    from sdt6d_warp.data.parts import PartLibrary

    lib = PartLibrary(["angle_bracket", "u_bolt", "elbow_fitting"])
    builder = PileBuilder(lib, samples_per_part=256, random_orientation_share=0.5, max_tilt_deg=5.0)
    tilted = []
    for seed in range(3):
        pile = builder.build(16, np.random.default_rng(seed))
        tilted += [_tilt_from_stable_deg(lib.parts[k], T[:3, :3]) > 10.0 for k, T in zip(pile.class_index, pile.poses_m2w)]
    assert 0.25 < np.mean(tilted) < 0.65, np.mean(tilted)
    flat = PileBuilder(lib, samples_per_part=256, random_orientation_share=0.0, max_tilt_deg=5.0)
    pile = flat.build(16, np.random.default_rng(0))
    assert max(_tilt_from_stable_deg(lib.parts[k], T[:3, :3]) for k, T in zip(pile.class_index, pile.poses_m2w)) < 5.5
