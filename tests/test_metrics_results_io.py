"""BOP CSV results and score JSON: round trips, the mm boundary, and errors that name the file and line."""
import json
import math
import os

import numpy as np
import pytest

from sdt6d_warp.metrics.bop_ap import EvalModel, GTInstance, ImageGT, evaluate_bop24
from sdt6d_warp.metrics.report import bop_table
from sdt6d_warp.data.symmetry import symmetry_transformations
from sdt6d_warp.metrics.results_io import (PoseEstimate, convert_length, read_bop_results, read_scores_json,
                                           write_bop_results, write_scores_json)


def _rot(a, b):
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]])


def test_convert_length():
    assert convert_length(12.5, "mm", "m") == pytest.approx(0.0125)
    np.testing.assert_allclose(convert_length([0.1, 0.2], "m", "mm"), [100.0, 200.0])
    assert convert_length(3.0, "mm", "mm") == 3.0
    with pytest.raises(ValueError, match="to_unit"):
        convert_length(1.0, "m", "cm")


def test_csv_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    ests = [PoseEstimate(int(s), int(i), int(o), float(rng.uniform()), _rot(*rng.uniform(0, 6, 2)),
                         rng.normal(size=3) * 0.3, 0.25)
            for s, i, o in [(1, 0, 8), (1, 0, 8), (1, 4, 0), (12, 7, 20)]]
    path = tmp_path / "sdt6d_ipd-val.csv"
    write_bop_results(path, ests)
    text = path.read_text()
    assert text.splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    back = read_bop_results(path)
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R, b.R)       # repr() round-trips floats exactly
        np.testing.assert_allclose(a.t, b.t, rtol=1e-15, atol=1e-17)
    # the file holds millimetres
    first_t = [float(v) for v in text.splitlines()[1].split(",")[5].split()]
    np.testing.assert_allclose(first_t, ests[0].t * 1000.0, rtol=1e-15)


def test_reads_toolkit_style_file_without_header(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("2,5,1,0.75,1 0 0 0 1 0 0 0 1,10.0 -20.5 800,-1\n")
    (e,) = read_bop_results(path)
    assert (e.scene_id, e.im_id, e.obj_id, e.score, e.time) == (2, 5, 1, 0.75, -1.0)
    np.testing.assert_allclose(e.t, [0.01, -0.0205, 0.8])
    np.testing.assert_allclose(read_bop_results(path, unit="mm")[0].t, [10.0, -20.5, 800.0])


@pytest.mark.parametrize("line,match", [
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1", "7 comma-separated"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 1,1", "R must have 9"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 x,1", "t is not a list of numbers"),
    ("1,2,3,high,1 0 0 0 1 0 0 0 1,0 0 1,1", "score must be a number"),
    ("1,2.5,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1,1", "im_id must be an integer"),
    ("1,2,3,nan,1 0 0 0 1 0 0 0 1,0 0 1,1", "score must be finite"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, match):
    path = tmp_path / "bad.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1,1\n" + line + "\n")
    with pytest.raises(ValueError, match=match) as err:
        read_bop_results(path)
    assert f"{path}:3" in str(err.value)


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="no-such.csv"):
        read_bop_results("/nonexistent/no-such.csv")


def test_scores_json_and_table(tmp_path):
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    pts = np.array([[0.02, 0.02, 0.0], [-0.02, -0.02, 0.0]])
    models = {0: EvalModel(pts, 0.05, symmetry_transformations({})), 18: EvalModel(pts, 0.05, symmetry_transformations({}))}
    t = np.array([0.0, 0.0, 1.0])
    gt = {(0, 0): ImageGT([GTInstance(0, np.eye(3), t, 1.0), GTInstance(18, np.eye(3), t + [0.2, 0, 0], 1.0)], K, 2064)}
    ests = [PoseEstimate(0, 0, 0, 0.9, np.eye(3), t, 0.3)]
    scores = evaluate_bop24(ests, gt, models, device="cpu", exclude_obj_ids=[18])
    path = tmp_path / "scores.json"
    write_scores_json(path, scores)
    back = read_scores_json(path)
    assert back["AP"] == 1.0 and back["per_object"]["0"]["AP_MSSD"] == 1.0
    assert back["per_object"]["18"]["excluded"] is True
    json.loads(path.read_text())       # plain JSON (nan written as null)
    table = bop_table(scores)
    lines = table.splitlines()
    assert lines[0].split() == ["Metrics", "0"]            # the excluded object is not a column
    assert lines[2].split() == ["MSPD", "1.000"]
    assert "AP25mm 1.000" in table and "excluded objects: 18" in table
