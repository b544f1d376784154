"""`sdt6d eval-bop` against the real BOP toolkit: golden figures produced by running
bop_toolkit's eval_bop24_pose.py (its code stays out of this repository, only its outputs are
here) on the small IPD-style dataset and results CSV in tests/data/bop_golden/. Both the
toolkit's per-estimate MSSD / MSPD errors and its final scores must be reproduced to 1e-6.
How the files were made and how to regenerate them: tests/golden/README.md."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sdt6d_warp.commands import main
from sdt6d_warp.metrics.bop_eval import bop24_inputs, open_for_scoring
from sdt6d_warp.metrics.pose_error import mspd_batch, mssd_batch
from sdt6d_warp.metrics.results_io import read_bop_results

GOLDEN = Path(__file__).parent / "data" / "bop_golden"
DATASET = GOLDEN / "ipd"
RESULTS = GOLDEN / "sdt6dgolden_ipd-test.csv"
TOL = 1e-6


def test_final_scores_match_the_toolkit(tmp_path):
    out = tmp_path / "scores.json"
    rc = main(["eval-bop", "--dataset", str(DATASET), "--results", str(RESULTS), "--split", "test",
                   "--out", str(out), "--device", "cpu"])
    assert rc == 0
    ours = json.loads(out.read_text())
    theirs = json.loads((GOLDEN / "bop_toolkit_scores_bop24.json").read_text())
    assert ours["sensor"] == "photoneo"  # IPD is scored in the photoneo frame, the toolkit's eval_sensor
    for key, value in theirs.items():
        mine = ours["average_time_per_image"] if key == "bop24_average_time_per_image" else ours[key]
        assert mine == pytest.approx(value, abs=TOL), key
    assert 0.3 < theirs["bop24_mAP"] < 0.9  # neither trivially perfect nor empty


def test_per_estimate_errors_match_the_toolkit():
    errors = json.loads((GOLDEN / "bop_toolkit_errors.json").read_text())
    models, gt = bop24_inputs(open_for_scoring(DATASET, "test"))
    estimates = {(e.scene_id, e.im_id, e.obj_id, round(e.score, 6)): e for e in read_bop_results(RESULTS, unit="m")}
    # the toolkit lists every estimate of an object present in its image, with an error per GT
    # instance of that object
    present = {k for k in estimates if any(g.obj_id == k[2] for g in gt[k[0], k[1]].instances)}
    listed = {(r["scene_id"], r["im_id"], r["obj_id"], round(r["score"], 6)) for r in errors["mssd"]}
    assert listed == present and len(listed) == 40
    checked = {"mssd": 0, "mspd": 0, "inf": 0}
    for kind in ("mssd", "mspd"):
        for row in errors[kind]:
            e = estimates[row["scene_id"], row["im_id"], row["obj_id"], round(row["score"], 6)]
            image, model = gt[row["scene_id"], row["im_id"]], models[row["obj_id"]]
            for gt_id, want in row["errors"].items():
                g = image.instances[int(gt_id)]
                assert g.obj_id == row["obj_id"]
                args = (e.R[None], e.t[None], g.R[None], g.t[None])
                if kind == "mssd":
                    got = 1000.0 * float(mssd_batch(*args, model.pts, model.syms,
                                                    early_out_diameter=model.diameter)[0])  # mm, as the toolkit
                else:
                    got = float(mspd_batch(*args, image.K, model.pts, model.syms)[0])  # pixels
                if math.isinf(want):
                    assert math.isinf(got), (kind, row, gt_id)
                    checked["inf"] += 1
                else:
                    assert got == pytest.approx(want, abs=TOL), (kind, row, gt_id)
                checked[kind] += 1
    assert checked["mssd"] == checked["mspd"] > 40 and checked["inf"] > 0


def test_golden_dataset_has_symmetric_and_low_visibility_cases():
    # what the figures exercise: discrete and continuous symmetries, GT below visib 0.1
    info = json.loads((DATASET / "models_eval" / "models_info.json").read_text())
    assert any("symmetries_continuous" in v for v in info.values())
    assert any(len(v.get("symmetries_discrete", [])) > 5 for v in info.values())
    visib = [g["visib_fract"] for p in sorted((DATASET / "test").glob("*/scene_gt_info_photoneo.json"))
             for im in json.loads(p.read_text()).values() for g in im]
    assert min(visib) < 0.1 < max(visib)
    assert np.isfinite(visib).all()
