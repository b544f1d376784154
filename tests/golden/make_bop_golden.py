"""Writes the small IPD-style BOP dataset and the results CSV of perturbed poses that the BOP
toolkit golden files (tests/golden/bop_toolkit_*.json) were computed on.

    python tests/golden/make_bop_golden.py OUT_DIR     # OUT_DIR/ipd/... and OUT_DIR/sdt6dgolden_ipd-test.csv

The output is committed under tests/data/bop_golden/ (the test reads it from there, it does not
run this script), so that the golden figures stay tied to fixed files even if the part
generator changes; this script documents how they were made (seed 15, this repository's
procedural parts). The dataset is named and laid out as IPD (objects 0, 1, 4, 8, 10, 11, 14,
18, 19, 20; sensor photoneo, 2064x1544; scenes 0 and 3 of the test split), because the toolkit
only evaluates datasets it knows by name. Only the photoneo sensor is written: it is the one the
toolkit scores IPD in. Depth images are all zero: the metrics read only their width.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from sdt6d_warp.data import parts as P
from sdt6d_warp.data.synth import write_ply_mm
from sdt6d_warp.data.symmetry import rotation_about_axis

SEED = 15
OBJ_IDS = [0, 1, 4, 8, 10, 11, 14, 18, 19, 20]
SCENES = [0, 3]
IMAGES_PER_SCENE = 3
WIDTH, HEIGHT = 2064, 1544
K = [2300.0, 0.0, 1031.5, 0.0, 2300.0, 771.5, 0.0, 0.0, 1.0]


def make_parts():
    makers = [P.angle_bracket, P.corner_bracket, P.thin_t_bracket, P.hex_nut, P.spur_gear, P.u_bolt,
              P.elbow_fitting, P.flanged_fitting, P.hex_nut, P.spur_gear]
    kwargs = [{}, {}, {}, {}, {}, {}, {}, {}, {"across_flats": 0.03, "height": 0.014}, {"teeth": 9}]
    return {oid: make(obj_id=oid, **kw) for oid, make, kw in zip(OBJ_IDS, makers, kwargs)}


def random_rotation(rng):
    return Rotation.random(random_state=rng).as_matrix()


def write(out: Path) -> None:
    rng = np.random.default_rng(SEED)
    root = out / "ipd"
    parts = make_parts()
    info = {}
    for oid, part in parts.items():  # the meshes once, in models_eval/ (what both evaluators read)
        write_ply_mm(root / "models_eval" / f"obj_{oid:06d}.ply", part.vertices, part.faces)
        info[str(oid)] = part.model_info()
    for folder in ("models", "models_eval"):
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / "models_info.json").write_text(json.dumps(info, indent=1))
    targets, rows = [], ["scene_id,im_id,obj_id,score,R,t,time"]
    for sid in SCENES:
        scene = root / "test" / f"{sid:06d}"
        (scene / "depth_photoneo").mkdir(parents=True)
        cams, gts, infos = {}, {}, {}
        for im in range(IMAGES_PER_SCENE):
            Image.fromarray(np.zeros((HEIGHT, WIDTH), np.uint16)).save(scene / "depth_photoneo" / f"{im:06d}.png")
            cams[str(im)] = {"cam_K": K, "depth_scale": 0.1, "cam_R_w2c": np.eye(3).reshape(-1).tolist(),
                             "cam_t_w2c": [0.0, 0.0, 0.0]}
            chosen = rng.choice(OBJ_IDS, size=6, replace=True)  # repeats: several instances of one object
            gts[str(im)], infos[str(im)] = [], []
            ests = []
            for oid in chosen:
                R = random_rotation(rng)
                t = np.array([rng.uniform(-150, 150), rng.uniform(-110, 110), rng.uniform(650, 900)])  # mm
                visib = float(rng.choice([rng.uniform(0.0, 0.09), rng.uniform(0.1, 1.0)], p=[0.2, 0.8]))
                gts[str(im)].append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": int(oid)})
                infos[str(im)].append({"visib_fract": visib, "px_count_visib": int(1000 * visib)})
                kind = rng.choice(["near", "sym", "far", "miss", "dup"], p=[0.45, 0.15, 0.15, 0.1, 0.15])
                if kind == "miss":
                    continue
                part = parts[int(oid)]
                if kind == "sym" and part.symmetries_discrete:
                    S = part.symmetries_discrete[rng.integers(len(part.symmetries_discrete))]
                    R_e, t_e = R @ S[:3, :3], R @ (1000.0 * S[:3, 3]) + t + rng.normal(size=3)
                else:
                    angle = {"near": rng.uniform(0, 0.25), "sym": rng.uniform(0, 0.1), "far": rng.uniform(0.3, 1.5),
                             "dup": rng.uniform(0, 0.2)}[kind]
                    R_e = rotation_about_axis(angle, rng.normal(size=3)) @ R
                    t_e = t + rng.normal(size=3) * {"near": 4.0, "sym": 2.0, "far": 25.0, "dup": 6.0}[kind]
                ests.append((int(oid), float(rng.uniform(0.05, 1.0)), R_e, t_e))
                if kind == "dup":  # a second, lower-scored estimate of the same instance: a false positive
                    ests.append((int(oid), float(rng.uniform(0.0, 0.05)), R_e, t_e + rng.normal(size=3) * 3.0))
            # an estimate of an object with no instance in the image
            absent = [o for o in OBJ_IDS if o not in set(int(c) for c in chosen)]
            ests.append((int(absent[0]), 0.5, random_rotation(rng), np.array([0.0, 0.0, 800.0])))
            elapsed = float(rng.uniform(0.1, 0.5))
            for oid, score, R_e, t_e in ests:
                rows.append(f"{sid},{im},{oid},{score:.6f},{' '.join(f'{v:.9f}' for v in R_e.reshape(-1))},"
                            f"{' '.join(f'{v:.6f}' for v in t_e)},{elapsed:.4f}")
            targets.append({"scene_id": sid, "im_id": im})
        for name, obj in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
            (scene / f"{name}_photoneo.json").write_text(json.dumps(obj, indent=1))
    (root / "test_targets_bop24.json").write_text(json.dumps(targets, indent=1))
    (root / "camera_photoneo.json").write_text(json.dumps({"width": WIDTH, "height": HEIGHT, "depth_scale": 0.1,
                                                           "fx": K[0], "fy": K[4], "cx": K[2], "cy": K[5]}))
    (out / "sdt6dgolden_ipd-test.csv").write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    write(Path(sys.argv[1]))
