"""`sdt6d eval-bop` end to end on a generated BOP dataset: exact GT scores 1, a known translation
scores the hand-counted fraction of thresholds, models_eval/ is preferred, empty results score 0,
and malformed input names the file. Estimates are written from the raw scene_gt JSON (not
through the loader) so the loader-to-metrics bridge is checked against the files themselves."""
import json
import shutil

import numpy as np
import pytest

from sdt6d_warp.commands import main
from sdt6d_warp.data.pile import BinSpec
from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset
from sdt6d_warp.metrics.bop_ap import BOP24_ERROR_TYPES

REFERENCE = "cam0"
THRESHOLDS = {et.name: np.asarray(et.thresholds) for et in BOP24_ERROR_TYPES}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_bop")
    gen = SceneGenerator(rig=CameraRig(num_cameras=3, image_sizes=((160, 128),)),
                         bin_spec=BinSpec(inner_size=(0.16, 0.12), height=0.08), num_objects=5, device="cpu",
                         samples_per_part=512)
    write_bop_dataset(gen, root, 2, seed=3, split="train", contact_sheet=False)
    return root


def _raw_gt(root):
    """[(scene_id, im_id, obj_id, R (9,), t mm (3,), visib_fract)] of the reference camera, from the files."""
    out = []
    for scene in sorted((root / "train").iterdir()):
        gts = json.loads((scene / f"scene_gt_{REFERENCE}.json").read_text())
        infos = json.loads((scene / f"scene_gt_info_{REFERENCE}.json").read_text())
        for im, entries in gts.items():
            for g, info in zip(entries, infos[im]):
                out.append((int(scene.name), int(im), g["obj_id"], np.array(g["cam_R_m2c"]), np.array(g["cam_t_m2c"]),
                            info["visib_fract"]))
    return out


def _write_csv(path, rows):
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for sid, im, oid, R, t_mm in rows:
        lines.append(f"{sid},{im},{oid},1.0,{' '.join(repr(float(v)) for v in R)},{' '.join(repr(float(v)) for v in t_mm)},-1")
    path.write_text("\n".join(lines) + "\n")


def _eval(root, csv, out, *extra):
    rc = main(["eval-bop", "--dataset", str(root), "--results", str(csv), "--split", "train", "--out", str(out),
                   "--device", "cpu", *extra])
    assert rc == 0 and out.is_file()
    return json.loads(out.read_text())


def _diameters_mm(root, folder="models"):
    return {int(k): v["diameter"] for k, v in json.loads((root / folder / "models_info.json").read_text()).items()}


def test_exact_gt_scores_one(dataset, tmp_path, capsys):
    gt = _raw_gt(dataset)
    _write_csv(tmp_path / "gt.csv", [(s, i, o, R, t) for s, i, o, R, t, _ in gt])
    scores = _eval(dataset, tmp_path / "gt.csv", tmp_path / "scores.json")
    visible = {g[2] for g in gt if g[5] >= 0.1}
    assert len(visible) >= 3
    assert set(scores["objects_scored"]) == visible
    for key in ("AP_MSSD", "AP_MSPD", "AP_MSSD_mm", "AP", "AP25", "AP25mm"):
        assert scores[key] == 1.0, key
    for o in visible:
        row = scores["per_object"][str(o)]
        assert row["num_gt"] == sum(1 for g in gt if g[2] == o and g[5] >= 0.1)
        assert row["AP_MSSD"] == row["AP_MSPD"] == row["AP_MSSD_mm"] == 1.0
    assert scores["num_images"] == 2 and scores["num_estimates"] == len(gt) and scores["num_estimates_unscored"] == 0
    printed = capsys.readouterr().out
    assert "MSSDmm" in printed and "AP 1.000" in printed


def _shift_fraction(diameter_mm):
    """A shift, as a fraction of the diameter, between the MSSD thresholds 0.25 and 0.30 and at
    least ~0.4 mm from every mm threshold (even mm), so each threshold's outcome is unambiguous."""
    best, best_margin = None, -1.0
    for f in np.linspace(0.26, 0.29, 61):
        shift = f * diameter_mm
        margin = abs(shift / 2.0 - np.round(shift / 2.0)) * 2.0
        if margin > best_margin:
            best, best_margin = f, margin
    assert best_margin > 0.4
    return best


def test_known_translation_scores_hand_counted_fraction(dataset, tmp_path):
    gt = _raw_gt(dataset)
    diam = _diameters_mm(dataset)
    rows, shift_mm = [], {}
    for s, i, o, R, t, _v in gt:
        shift_mm[o] = _shift_fraction(diam[o]) * diam[o]
        rows.append((s, i, o, R, t + np.array([shift_mm[o], 0.0, 0.0])))   # along the camera's x axis
    _write_csv(tmp_path / "shifted.csv", rows)
    scores = _eval(dataset, tmp_path / "shifted.csv", tmp_path / "scores.json")
    objs = scores["objects_scored"]
    for o in objs:
        row = scores["per_object"][str(o)]
        # MSSD = the shift: thresholds 0.05 .. 0.25 of the diameter fail, 0.30 .. 0.50 pass
        assert row["AP_MSSD"] == pytest.approx(5 / 10, abs=1e-12), o
        expected_mm = np.count_nonzero(THRESHOLDS["mssd_mm"] > shift_mm[o]) / 10
        assert row["AP_MSSD_mm"] == pytest.approx(expected_mm, abs=1e-12), (o, shift_mm[o])
        per_th = np.array(scores["per_threshold"]["mssd"]["ap"][str(o)])
        np.testing.assert_array_equal(per_th, (THRESHOLDS["mssd"] > 0.27).astype(float))
    assert scores["AP_MSSD"] == pytest.approx(0.5, abs=1e-12)
    assert scores["AP_MSSD_mm"] == pytest.approx(np.mean([np.count_nonzero(THRESHOLDS["mssd_mm"] > shift_mm[o]) / 10
                                                          for o in objs]), abs=1e-12)

    # an excluded object is reported but left out of the means
    dropped = objs[0]
    ex = _eval(dataset, tmp_path / "shifted.csv", tmp_path / "ex.json", "--exclude", str(dropped))
    assert dropped not in ex["objects_scored"] and ex["per_object"][str(dropped)]["excluded"]
    rest = [o for o in objs if o != dropped]
    assert ex["AP_MSSD_mm"] == pytest.approx(np.mean([scores["per_object"][str(o)]["AP_MSSD_mm"] for o in rest]), abs=1e-12)

    # models_eval/ (here with doubled diameters) takes precedence over models/: the same shift is
    # now ~0.135 of the diameter, so 0.15 .. 0.50 pass
    with_eval = tmp_path / "with_eval"
    shutil.copytree(dataset, with_eval)
    shutil.copytree(with_eval / "models", with_eval / "models_eval")
    info = json.loads((with_eval / "models_eval" / "models_info.json").read_text())
    for v in info.values():
        v["diameter"] *= 2.0
    (with_eval / "models_eval" / "models_info.json").write_text(json.dumps(info))
    ev = _eval(with_eval, tmp_path / "shifted.csv", tmp_path / "ev.json")
    for o in objs:
        assert ev["per_object"][str(o)]["AP_MSSD"] == pytest.approx(8 / 10, abs=1e-12), o
        assert ev["per_object"][str(o)]["AP_MSSD_mm"] == scores["per_object"][str(o)]["AP_MSSD_mm"]


def test_empty_results_score_zero(dataset, tmp_path):
    for name, text in (("empty.csv", ""), ("header.csv", "scene_id,im_id,obj_id,score,R,t,time\n")):
        (tmp_path / name).write_text(text)
        scores = _eval(dataset, tmp_path / name, tmp_path / f"{name}.json")
        assert scores["num_estimates"] == 0 and len(scores["objects_scored"]) >= 3
        for key in ("AP_MSSD", "AP_MSPD", "AP_MSSD_mm", "AP"):
            assert scores[key] == 0.0, (name, key)


def test_malformed_results_name_the_file(dataset, tmp_path, capsys):
    def refused(*argv):
        assert main(["eval-bop", "--dataset", str(dataset), *map(str, argv)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sdt6d eval: "), err
        return err[0]

    bad = tmp_path / "broken_results.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500\n")
    line = refused("--results", bad, "--split", "train", "--out", tmp_path / "s.json")
    assert str(bad) in line and "7 comma-separated fields" in line
    assert not (tmp_path / "s.json").exists()
    assert "missing.csv" in refused("--results", tmp_path / "missing.csv", "--split", "train")
    (tmp_path / "fine.csv").write_text("")
    assert "no_such_split" in refused("--results", tmp_path / "fine.csv", "--split", "no_such_split")
