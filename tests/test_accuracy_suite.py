"""The accuracy suite on the shipped checkpoint, 2 bins per level: the report is complete, its
figures are those `sdt6d eval` prints for the same predictions, its recall-by-visibility curve is
what a per-image matching at MSSD < 0.2 x diameter (overlay.match_estimates) gives, the levels
hold the parts they promise (every kind, stacked in the full bins), and the comparison and the
checks of held-out seeds and report files speak up."""
import json
from importlib.metadata import entry_points

import numpy as np
import pytest

from sdt6d_warp.suite_levels import LEVELS

BINS = 2


def sdt6d_main():
    """The installed `sdt6d` command's entry point (whichever module the package gives it)."""
    return next(iter(entry_points(group="console_scripts", name="sdt6d"))).load()


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    from sdt6d_warp.shipped import PRETRAINED
    from sdt6d_warp.suite import run_suite
    from sdt6d_warp.suite_report import write_report

    out = tmp_path_factory.mktemp("suite")
    report = run_suite(PRETRAINED, out, bins=BINS, device="cpu", device_name="CPU (test)", progress=False)
    json_path, png = write_report(report, out / "suite_report.json")
    return out, report, json_path, png


def _dataset(out, level):
    from sdt6d_warp.data.bop import BopDataset

    return BopDataset(out / "datasets" / level, split="test")


def test_report_is_complete(suite_run):
    from sdt6d_warp.train.checkpoint import load_model
    from sdt6d_warp.shipped import PRETRAINED
    from sdt6d_warp.data.parts import PartLibrary

    out, report, json_path, png = suite_run
    written = json.loads(json_path.read_text())
    assert written["suite"]["version"] == report["suite"]["version"] and written["recall_curve_png"] == png.name
    assert png.is_file() and not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temporary files
    _, config, step = load_model(PRETRAINED, "cpu")
    names = {p.obj_id: p.name for p in PartLibrary(config.data.parts).parts}
    assert report["checkpoint"]["global_step"] == step and report["device"] == "CPU (test)"
    assert [lv["name"] for lv in written["suite"]["levels"]] == list(LEVELS) and set(written["levels"]) == set(LEVELS)
    for name, lv in written["levels"].items():
        lo, hi = LEVELS[name].num_objects
        dataset = _dataset(out, name)
        samples = [dataset[i] for i in range(len(dataset))]
        assert len(samples) == BINS
        counts = [s.num_objects for s in samples]
        assert lv["parts_per_bin"]["min"] == min(counts) and lv["parts_per_bin"]["max"] == max(counts)
        assert lo <= min(counts) <= max(counts) <= hi
        for key in ("AP", "AP25", "AP25mm", "AP_MSSD", "AP_MSPD", "AP_MSSD_mm"):
            assert 0.0 <= lv[key] <= 1.0, (name, key)
        assert lv["AP"] == pytest.approx(0.5 * (lv["AP_MSSD"] + lv["AP_MSPD"]), abs=1e-12)
        # one row per object in the bins, named as the library names it
        in_gt = sorted({int(o) for s in samples for o in s.obj_ids})
        assert sorted(int(o) for o in lv["per_object"]) == in_gt
        for obj, row in lv["per_object"].items():
            assert row["name"] == names[int(obj)]
            assert row["AP"] == pytest.approx(0.5 * (row["AP_MSSD"] + row["AP_MSPD"]), abs=1e-12)
        # the curve bins every GT of the reference views once, in ten bins of 0.1
        r = lv["recall_by_visibility"]
        assert len(r["bin_edges"]) == 11 and sum(r["num_gt"]) == sum(counts)
        # the objects' curves split the level's
        per_object = [row["recall_by_visibility"] for row in lv["per_object"].values()]
        assert np.sum([o["num_gt"] for o in per_object], 0).tolist() == r["num_gt"]
        assert np.sum([o["found"] for o in per_object], 0).tolist() == r["found"]
        for k, sec in lv["seconds_per_scene"].items():
            assert sec["median"] > 0 and sec["mean"] > 0, k
        stages = sum(lv["seconds_per_scene"][k]["mean"] for k in ("fusion", "forward", "decoding", "icp"))
        assert stages <= lv["seconds_per_scene"]["total"]["mean"] * 1.001
        assert lv["peak_memory"]["bytes"] > 50 * 2**20 and lv["peak_memory"]["what"]
        assert lv["num_estimates"] > 0
    assert max(lv["AP"] for lv in written["levels"].values()) > 0.3  # a trained model: the figures are not all 0


def test_figures_equal_sdt6d_eval(suite_run, tmp_path, capsys):
    out, report, _, _ = suite_run
    main = sdt6d_main()
    for name, lv in report["levels"].items():
        scores_json = tmp_path / f"{name}_scores.json"
        assert main(["eval", "--dataset", lv["dataset"], "--results", lv["results"], "--split", "test",
                     "--out", str(scores_json)]) == 0
        printed = capsys.readouterr().out
        assert f"AP {lv['AP']:.3f}" in printed
        ev = json.loads(scores_json.read_text())
        for key in ("AP", "AP25", "AP25mm", "AP_MSSD", "AP_MSPD", "AP_MSSD_mm"):
            assert lv[key] == pytest.approx(ev[key], abs=1e-12), (name, key)
        assert set(lv["per_object"]) == set(ev["per_object"])
        for obj, row in lv["per_object"].items():
            for key in ("AP_MSSD", "AP_MSPD", "AP_MSSD_mm", "num_gt"):
                assert row[key] == pytest.approx(ev["per_object"][obj][key], abs=1e-12), (name, obj, key)


def test_recall_by_visibility_matches_a_per_image_matching(suite_run):
    """Reference: per image, the 100 best estimates matched greedily by score to the GT of lowest
    MSSD below 0.2 x diameter (overlay.match_estimates), GT binned by their visib_fract."""
    from sdt6d_warp.metrics.bop_ap import keep_top_estimates_per_image
    from sdt6d_warp.metrics.bop_eval import eval_models
    from sdt6d_warp.metrics.results_io import read_bop_results
    from sdt6d_warp.overlay import match_estimates

    out, report, _, _ = suite_run
    for name, lv in report["levels"].items():
        dataset = _dataset(out, name)
        kept, _ = keep_top_estimates_per_image(read_bop_results(lv["results"]))
        num, found = np.zeros(10, int), np.zeros(10, int)
        for i in range(len(dataset)):
            s = dataset[i]
            ref = s.reference_view
            mine = [e for e in kept if e.scene_id == s.scene_id and e.im_id == s.image_ids[ref]]
            poses = np.tile(np.eye(4), (len(mine), 1, 1))
            for k, e in enumerate(mine):
                poses[k, :3, :3], poses[k, :3, 3] = e.R, e.t
            models = eval_models(dataset, set(s.obj_ids) | {e.obj_id for e in mine})
            match = match_estimates([e.obj_id for e in mine], [e.score for e in mine], poses, s.obj_ids,
                                    s.poses_m2c(ref), models, threshold=0.2)
            bins = np.minimum((s.visib_fract[:, ref] * 10 + 1e-9).astype(int), 9)
            np.add.at(num, bins, 1)
            np.add.at(found, bins, match.found.astype(int))
        r = lv["recall_by_visibility"]
        assert r["num_gt"] == num.tolist() and r["found"] == found.tolist(), name
        assert found.sum() > 0


def test_levels_hold_every_kind_and_the_full_bins_stack(suite_run):
    """Every typical and full bin holds every kind of the checkpoint's parts; in the full bins
    at least a third of the parts rest on other parts (their lowest point above the floor)."""
    out, report, _, _ = suite_run
    kinds = {int(o) for o in report["checkpoint"]["parts"]}
    for name in ("typical", "full"):
        dataset = _dataset(out, name)
        for i in range(len(dataset)):
            assert {int(o) for o in dataset[i].obj_ids} == kinds, (name, i)
    dataset = _dataset(out, "full")
    above, counted = [], []
    for i in range(len(dataset)):
        s = dataset[i]
        for obj, pose, visib in zip(s.obj_ids, s.poses_m2w, s.visib_fract[:, s.reference_view]):
            pts, _ = dataset.model(int(obj))  # the mesh's vertices, read back from models/
            above.append((pts @ pose[:3, :3].T + pose[:3, 3])[:, 2].min() > 0.002)
            counted.append(visib >= 0.1)
    assert np.mean(above) > 1 / 3, np.mean(above)
    # the report's split of the counted GT into parts on the floor and parts on other parts
    support = report["levels"]["full"]["recall_by_support"]
    above, counted = np.array(above), np.array(counted)
    assert support["parts"]["num_gt"] == int((above & counted).sum())
    assert support["floor"]["num_gt"] == int((~above & counted).sum())


def test_failure_modes_split_every_counted_gt(suite_run):
    out, report, _, _ = suite_run
    for name, lv in report["levels"].items():
        r = lv["recall_by_visibility"]
        found_counted = sum(f for f, lo in zip(r["found"], r["bin_edges"]) if lo >= 0.1 - 1e-9)
        assert sum(row["failures"]["found"] for row in lv["per_object"].values()) == found_counted
        for obj, row in lv["per_object"].items():
            f = row["failures"]
            assert f["num_gt"] == row["num_gt"]
            assert f["found"] + f["wrong_pose"] + f["wrong_class"] + f["missed"] == f["num_gt"]
            assert sum(f["taken_for"].values()) == f["wrong_class"] and int(obj) not in f["taken_for"]


def test_failure_modes_tell_pose_class_and_miss_apart():
    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.symmetry import rotation_about_axis
    from sdt6d_warp.metrics.bop_ap import GTInstance, ImageGT, evaluate_bop24
    from sdt6d_warp.metrics.failure_modes import failure_modes
    from sdt6d_warp.metrics.results_io import PoseEstimate
    from sdt6d_warp.metrics.sample_eval import eval_models_of_parts

    lib = PartLibrary(["angle_bracket", "u_bolt"])
    models = eval_models_of_parts(lib.parts)
    bracket, bolt = (p.obj_id for p in lib.parts)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    at = lambda x: np.array([x, 0.0, 0.6])  # noqa: E731
    centre = {o: m.pts.mean(0) for o, m in models.items()}  # where failure_modes places a model
    # four brackets in a row, 0.1 m apart (centres 0.1 m apart), and one only 5 % visible
    gts = [GTInstance(bracket, np.eye(3), at(0.1 * i), 1.0) for i in range(4)] + [GTInstance(bracket, np.eye(3), at(0.5), 0.05)]
    image = ImageGT(gts, K, 640)
    turned = rotation_about_axis(np.pi / 2, [1, 0, 0])  # not a symmetry of the bracket
    aimed = lambda obj, R, i, miss=0.0: at(0.1 * i) + centre[bracket] - R @ centre[obj] + miss  # noqa: E731
    est = [PoseEstimate(0, 0, bracket, 0.9, np.eye(3), aimed(bracket, np.eye(3), 0)),  # GT 0 found
           PoseEstimate(0, 0, bracket, 0.8, turned, aimed(bracket, turned, 1)),        # GT 1: right object, wrong pose
           PoseEstimate(0, 0, bolt, 0.7, np.eye(3), aimed(bolt, np.eye(3), 2, 0.004))]  # GT 2: taken for a U-bolt
    # GT 3: nothing near it
    scores = evaluate_bop24(est, {(0, 0): image}, models, gt_matches=True)
    f = failure_modes(est, {(0, 0): image}, models, scores["gt_matches"])
    assert set(f) == {bracket}  # only objects with counted GT; GT 4 (5 % visible) is not counted
    assert f[bracket] == {"num_gt": 4, "found": 1, "wrong_pose": 1, "wrong_class": 1, "missed": 1,
                          "taken_for": {bolt: 1}}


def test_compare_prints_both_reports_side_by_side(suite_run):
    from sdt6d_warp.suite_report import compare_reports, read_report

    _, _, json_path, _ = suite_run
    a = read_report(json_path)
    b = json.loads(json.dumps(a))
    b["levels"]["typical"]["AP"] = a["levels"]["typical"]["AP"] - 0.25
    text = compare_reports(a, b)
    for name in LEVELS:
        assert f"== {name}" in text
    typical = text[text.index("== typical"):text.index("== full")]
    ap_line = next(line for line in typical.splitlines() if line.startswith("AP "))
    assert f"{a['levels']['typical']['AP']:.3f}" in ap_line and "-0.250" in ap_line


def test_bad_inputs_are_named(tmp_path):
    from sdt6d_warp.suite import SuiteError, run_suite
    from sdt6d_warp.suite_levels import check_held_out, levels_named
    from sdt6d_warp.suite_report import read_report
    from sdt6d_warp.train.config import DataConfig

    with pytest.raises(ValueError, match="data.train_seed is 7201"):
        check_held_out(DataConfig(train_seed=7201), LEVELS.values())
    with pytest.raises(ValueError, match="unknown suite level"):
        levels_named(["crowded"])
    with pytest.raises(SuiteError, match="no such file"):
        run_suite(tmp_path / "missing.pt", tmp_path / "out")
    (tmp_path / "other.json").write_text(json.dumps({"AP": 0.5}))
    with pytest.raises(ValueError, match="other.json: not an accuracy suite report"):
        read_report(tmp_path / "other.json")
    assert not (tmp_path / "out").exists()
