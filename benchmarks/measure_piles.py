"""How the generator's piles look at each accuracy-suite level: stacking, contacts and the tilt of
parts away from a pose they could rest in on a flat floor.

For piles of each level's part counts (sdt6d_warp.suite_levels; the pile stream of the level's
seed, all eight parts, every kind in a bin as the suite draws them):
  on floor     share of parts whose lowest surface point is within 1 mm of the bin floor (the
               rest rest on other parts)
  contacts     other parts within 2 mm of a part's surface samples, per part
  top          height of the pile's highest point (mm; the bin's walls are 110 mm)
  tilt         per part, the angle between the world's up direction and the nearest "up" of
               the part's stable poses on a plane (trimesh.poses.compute_stable_poses, as the
               pile builder uses them): 0 for a part lying as it would on a floor; median and
               share above 20 degrees, for parts on the floor and parts resting on others.
A physical heap tilts the parts that rest on others to the slope they rest on; the generator
draws every orientation before the drop (a stable pose tilted up to max_tilt_deg, or a random
one for random_orientation_share of the parts), so its upper layers lie nearly as flat as the
floor layer. This measures how far that holds.

  python benchmarks/measure_piles.py --piles 20
"""
from __future__ import annotations

import argparse

import numpy as np


def tilt_from_stable(R: np.ndarray, stable_R: np.ndarray) -> float:
    """Degrees between world up in the model frame and the nearest stable pose's up."""
    up = R.T @ np.array([0.0, 0.0, 1.0])
    ups = np.einsum("kij,i->kj", stable_R, np.array([0.0, 0.0, 1.0]))  # S^T z for each stable pose
    return float(np.degrees(np.arccos(np.clip(ups @ up, -1.0, 1.0))).min())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--piles", type=int, default=20, help="piles per level (default 20)")
    args = ap.parse_args()
    from scipy.spatial import cKDTree

    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.pile import PileBuilder, surface_samples
    from sdt6d_warp.data.synth import draw_classes
    from sdt6d_warp.suite_levels import LEVELS

    library = PartLibrary()
    piles = PileBuilder(library)
    rng0 = np.random.default_rng(0)
    samples = [surface_samples(p.vertices, p.faces, 1500, rng0) for p in library]
    stable = [s for s, _ in piles._stable]
    print(f"{'level':>8} {'parts':>6} {'on floor':>9} {'contacts':>9} {'top mm':>7} | tilt deg (median, > 20 deg): "
          f"{'on floor':>14} {'on parts':>14}")
    for level in LEVELS.values():
        floor, contacts, tops, tilt_floor, tilt_up, counts = [], [], [], [], [], []
        for k in range(args.piles):
            rng = np.random.default_rng([level.seed, k])
            n = int(rng.integers(level.num_objects[0], level.num_objects[1] + 1))
            pile = piles.build(n, rng, draw_classes("every_kind", len(library), n, rng))
            pts = [samples[c] @ P[:3, :3].T + P[:3, 3] for c, P in zip(pile.class_index, pile.poses_m2w)]
            lowest = np.array([p[:, 2].min() for p in pts])
            on_floor = lowest < 0.001
            trees = [cKDTree(p) for p in pts]
            touching = np.zeros(n, int)
            for i in range(n):
                for j in range(i + 1, n):
                    d, _ = trees[j].query(pts[i], distance_upper_bound=0.002)
                    if np.isfinite(d).any():
                        touching[i] += 1
                        touching[j] += 1
            tilts = np.array([tilt_from_stable(P[:3, :3], stable[c]) for c, P in zip(pile.class_index, pile.poses_m2w)])
            floor.append(on_floor.mean())
            contacts.append(touching.mean())
            tops.append(max(p[:, 2].max() for p in pts))
            tilt_floor += tilts[on_floor].tolist()
            tilt_up += tilts[~on_floor].tolist()
            counts.append(n)
        describe = lambda t: f"{np.median(t):5.1f}, {np.mean(np.asarray(t) > 20):4.0%}" if t else "-"  # noqa: E731
        print(f"{level.name:>8} {np.mean(counts):6.1f} {np.mean(floor):9.0%} {np.mean(contacts):9.2f} "
              f"{1e3 * np.mean(tops):7.1f} | {describe(tilt_floor):>41} {describe(tilt_up):>14}", flush=True)


if __name__ == "__main__":
    main()
