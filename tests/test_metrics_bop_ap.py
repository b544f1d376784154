"""BOP24 detection AP: hand-computed cases and a loop reference written the way the toolkit's scripts are."""
import math

import numpy as np
import pytest

from sdt6d_warp.data.symmetry import symmetry_transformations
from sdt6d_warp.metrics.bop_ap import (BOP24_ERROR_TYPES, EvalModel, GTInstance, ImageGT, coco_interpolated_ap,
                                       evaluate_bop24, greedy_match, keep_top_estimates_per_image)
from sdt6d_warp.metrics.results_io import PoseEstimate

I3 = np.eye(3)
K = np.array([[1000.0, 0.0, 320.0], [0.0, 1000.0, 240.0], [0.0, 0.0, 1.0]])
# a flat part in the model's z = 0 plane: at identity rotation every point has the same depth,
# so a sideways shift of dx moves every projection by f dx / z pixels
FLAT = np.array([[0.02, 0.02, 0.0], [-0.02, 0.02, 0.0], [0.02, -0.02, 0.0], [-0.02, -0.02, 0.0], [0.0, 0.0, 0.0]])
DIAM = 0.05
MODELS = {1: EvalModel(FLAT, DIAM, symmetry_transformations({})),
          2: EvalModel(FLAT, DIAM, symmetry_transformations({}))}
T0 = np.array([0.0, 0.0, 1.0])


def gt_image(*instances, width=640):
    return ImageGT([GTInstance(o, I3, t, v) for o, t, v in instances], K, width)


def est(im, obj, score, t, scene=0, R=I3):
    return PoseEstimate(scene, im, obj, score, R, t)


def shifted(dx):
    return T0 + np.array([dx, 0.0, 0.0])


# ---------------------------------------------------------------- COCO interpolation

def test_coco_interpolation_known_curves():
    # two points: precision 1 up to recall 0.5 (51 levels 0..0.50), then 0.5 (50 levels)
    assert coco_interpolated_ap([0.5, 1.0], [1.0, 0.5]) == pytest.approx((51 * 1.0 + 50 * 0.5) / 101, abs=1e-15)
    # the toolkit's own example: tp = [F, T, T, F, T, F] out of 6 targets
    tp = np.array([False, True, True, False, True, False])
    tpc, fpc = np.cumsum(tp), np.cumsum(~tp)
    ap = coco_interpolated_ap(tpc / 6, tpc / (tpc + fpc))
    # levels 0..0.33 see precision 2/3 (at recall 1/3), 0.34..0.50 see 0.6 (recall 1/2), the rest 0
    assert ap == pytest.approx((34 * (2 / 3) + 17 * 0.6) / 101, abs=1e-15)
    assert coco_interpolated_ap([], []) == 0.0
    assert coco_interpolated_ap([1.0], [1.0]) == 1.0


def test_greedy_match_takes_lowest_unmatched_error():
    errors = np.array([[0.3, 0.1, 0.2],    # best: GT 1
                       [0.05, 0.1, 0.2],   # GT 0 (lowest), GT 1 already taken
                       [0.3, 0.1, 0.2],    # GT 1 taken -> GT 2 under a loose threshold
                       [0.1, 0.1, 0.1]])   # only GT 2 may be left
    m = greedy_match(errors, [0.15, 0.25, 0.1])
    np.testing.assert_array_equal(m[0], [1, 0, -1, 2])
    np.testing.assert_array_equal(m[1], [1, 0, 2, -1])
    np.testing.assert_array_equal(m[2], [-1, 0, -1, -1])   # strictly below: 0.1 is not < 0.1
    # ties go to the lower GT index
    np.testing.assert_array_equal(greedy_match(np.array([[0.1, 0.1]]), [0.2]), [[0]])


def test_top_estimates_per_image():
    ests = [est(0, 1, s, T0) for s in (0.1, 0.9, 0.5)] + [est(1, 1, 0.2, T0)]
    kept, ignored = keep_top_estimates_per_image(ests, 2)
    assert ignored == 1
    assert [(e.im_id, e.score) for e in kept] == [(0, 0.9), (0, 0.5), (1, 0.2)]


# ---------------------------------------------------------------- hand-computed AP cases

def test_perfect_estimates():
    gt = {(0, 0): gt_image((1, T0, 0.9), (1, shifted(0.2), 0.5), (2, shifted(-0.2), 1.0)),
          (0, 1): gt_image((1, shifted(0.1), 0.3))}
    ests = [est(0, 1, 0.9, T0), est(0, 1, 0.8, shifted(0.2)), est(0, 2, 0.7, shifted(-0.2)), est(1, 1, 0.6, shifted(0.1))]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    for k in ("AP", "AP25", "AP25mm", "AP_MSSD", "AP_MSPD", "AP_MSSD_mm"):
        assert s[k] == 1.0, k
    assert s["per_object"][1]["num_gt"] == 3 and s["per_object"][2]["num_gt"] == 1


def test_empty_estimates():
    gt = {(0, 0): gt_image((1, T0, 0.9))}
    s = evaluate_bop24([], gt, MODELS, device="cpu")
    assert s["AP"] == 0.0 and s["AP25mm"] == 0.0
    assert s["average_time_per_image"] == -1.0


def test_duplicate_is_a_false_positive():
    gt = {(0, 0): gt_image((1, T0, 0.9)), (0, 1): gt_image((1, T0, 0.9))}
    ests = [est(0, 1, 0.9, T0), est(0, 1, 0.8, T0), est(1, 1, 0.7, T0)]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    # TP, FP (the duplicate), TP: recall .5 / .5 / 1, precision 1 / .5 / 2/3
    want = (51 * 1.0 + 50 * (2 / 3)) / 101
    for k in ("AP_MSSD", "AP_MSPD", "AP_MSSD_mm"):
        assert s[k] == pytest.approx(want, abs=1e-12), k


def test_mis_scored_estimates():
    gt = {(0, 0): gt_image((1, T0, 0.9)), (0, 1): gt_image((1, T0, 0.9))}
    # the highest score goes to a wrong pose: FP, TP, TP -> precision 2/3 at every recall level
    ests = [est(0, 1, 0.95, shifted(0.3)), est(0, 1, 0.5, T0), est(1, 1, 0.4, T0)]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    assert s["AP_MSSD"] == pytest.approx(2 / 3, abs=1e-12)
    assert s["AP"] == pytest.approx(2 / 3, abs=1e-12)


def test_thresholds_and_normalisations():
    # a sideways error of 11 mm on a part of diameter 50 mm seen from 1 m with f = 1000 px:
    # MSSD / d = 0.22 (correct from 0.25: 6 of 10), 11 mm (from 12 mm: 5 of 10), 11 px at W = 640
    # (from 15 px: 8 of 10)
    gt = {(0, 0): gt_image((1, T0, 1.0))}
    s = evaluate_bop24([est(0, 1, 0.9, shifted(0.011))], gt, MODELS, device="cpu")
    assert s["AP_MSSD"] == pytest.approx(0.6) and s["AP25"] == pytest.approx(0.6)
    assert s["AP_MSSD_mm"] == pytest.approx(0.5) and s["AP25mm"] == pytest.approx(0.5)
    assert s["AP_MSPD"] == pytest.approx(0.8)
    assert s["AP"] == pytest.approx(0.7)
    assert s["per_threshold"]["mssd"]["ap"][1] == [0.0] * 4 + [1.0] * 6
    # IPD's photoneo images are 2064 px wide: 11 px * 640 / 2064 = 3.4 px, correct everywhere
    gt_wide = {(0, 0): gt_image((1, T0, 1.0), width=2064)}
    assert evaluate_bop24([est(0, 1, 0.9, shifted(0.011))], gt_wide, MODELS, device="cpu")["AP_MSPD"] == 1.0
    # the same data kept in millimetres (mm_per_unit = 1) gives the same scores
    models_mm = {1: EvalModel(FLAT * 1000, DIAM * 1000, symmetry_transformations({}))}
    gt_mm = {(0, 0): ImageGT([GTInstance(1, I3, T0 * 1000, 1.0)], K, 640)}
    s_mm = evaluate_bop24([est(0, 1, 0.9, shifted(0.011) * 1000)], gt_mm, models_mm, mm_per_unit=1.0, device="cpu")
    for k in ("AP_MSSD", "AP_MSPD", "AP_MSSD_mm"):
        assert s_mm[k] == pytest.approx(s[k]), k


def test_mssd_early_out_in_the_evaluator():
    # two points 1 m off the model origin: a half turn plus a 2 m shift puts the first point back
    # in place (MSSD 0.2 m, under 0.45 d and 0.5 d for a 0.5 m diameter), but the centres are
    # 2 m >= d apart, so the toolkit scores it +inf
    pts = np.array([[1.0, 0.0, 0.0], [1.1, 0.0, 0.0]])
    models = {1: EvalModel(pts, 0.5, symmetry_transformations({}))}
    R_half = np.diag([-1.0, -1.0, 1.0])
    gt = {(0, 0): gt_image((1, np.array([0.0, 0.0, 3.0]), 1.0))}
    s = evaluate_bop24([est(0, 1, 0.9, np.array([2.0, 0.0, 3.0]), R=R_half)], gt, models, device="cpu")
    assert s["AP_MSSD"] == 0.0


def test_estimate_matched_to_low_visibility_gt_is_dropped():
    # GT 0 is 5 % visible, GT 1 90 %; one exact estimate on each
    gt = {(0, 0): gt_image((1, T0, 0.05), (1, shifted(0.2), 0.9))}
    ests = [est(0, 1, 0.9, T0), est(0, 1, 0.8, shifted(0.2))]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    # the first is neither TP nor FP, the hidden GT not counted: AP 1 (as an FP it would be 51/101)
    assert s["AP"] == 1.0
    assert s["per_object"][1]["num_gt"] == 1
    # an unmatched low-visibility GT is not a miss either
    s = evaluate_bop24([est(0, 1, 0.8, shifted(0.2))], gt, MODELS, device="cpu")
    assert s["AP"] == 1.0
    # an object seen only below the visibility limit has no AP and stays out of the mean
    gt2 = {(0, 0): gt_image((1, T0, 0.9), (2, shifted(-0.2), 0.05))}
    s = evaluate_bop24([est(0, 1, 0.9, T0)], gt2, MODELS, device="cpu")
    assert math.isnan(s["per_object"][2]["AP_MSSD"]) and s["objects_scored"] == [1] and s["AP"] == 1.0


def test_hundred_estimates_per_image_cut():
    # 100 wrong estimates of object 2 outscore the one right estimate of object 1 in the same image
    gt = {(0, 0): gt_image((1, T0, 1.0), (2, shifted(0.2), 1.0)), (0, 1): gt_image((2, T0, 1.0))}
    wrong = [est(0, 2, 0.2 + 0.005 * k, shifted(-0.3)) for k in range(100)]
    right = est(0, 1, 0.1, T0)
    other_image = [est(1, 2, 0.9, T0)]       # another image's estimates do not count against the cut
    s = evaluate_bop24(wrong + [right] + other_image, gt, MODELS, device="cpu")
    assert s["num_estimates_ignored"] == 1
    assert s["per_object"][1]["AP_MSSD"] == 0.0
    s = evaluate_bop24(wrong + [right] + other_image, gt, MODELS, device="cpu", max_estimates_per_image=None)
    assert s["per_object"][1]["AP_MSSD"] == 1.0


def test_estimates_of_absent_objects_and_unknown_images_are_not_scored():
    gt = {(0, 0): gt_image((1, T0, 1.0))}
    ests = [est(0, 1, 0.5, T0), est(0, 2, 0.9, T0), est(7, 1, 0.9, shifted(0.3))]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    assert s["AP"] == 1.0 and s["num_estimates_unscored"] == 2


def test_object_exclusion_and_mean_over_objects():
    gt = {(0, 0): gt_image((1, T0, 1.0), (2, shifted(0.2), 1.0))}
    ests = [est(0, 1, 0.9, T0), est(0, 2, 0.9, shifted(-0.3))]
    s = evaluate_bop24(ests, gt, MODELS, device="cpu")
    assert s["AP"] == pytest.approx(0.5)
    s = evaluate_bop24(ests, gt, MODELS, device="cpu", exclude_obj_ids=[2])
    assert s["AP"] == 1.0 and s["per_object"][2]["excluded"] and s["per_object"][2]["AP_MSSD"] == 0.0


def test_run_time_per_image():
    gt = {(0, 0): gt_image((1, T0, 1.0)), (0, 1): gt_image((1, T0, 1.0))}
    ests = [PoseEstimate(0, 0, 1, 0.9, I3, T0, 0.5), PoseEstimate(0, 1, 1, 0.9, I3, T0, 1.5)]
    assert evaluate_bop24(ests, gt, MODELS, device="cpu")["average_time_per_image"] == pytest.approx(1.0)
    ests.append(PoseEstimate(0, 1, 1, 0.2, I3, T0, 0.7))
    with pytest.raises(ValueError, match="run time"):
        evaluate_bop24(ests, gt, MODELS, device="cpu")


def test_missing_model_is_an_error():
    with pytest.raises(KeyError, match="object 5"):
        evaluate_bop24([], {(0, 0): gt_image((5, T0, 1.0))}, MODELS, device="cpu")


# ---------------------------------------------------------------- loop reference, toolkit structure

def _ref_errors(e, g, model, kind):
    pts = model.pts
    if kind == "mssd":
        if np.linalg.norm(e.t - g.t) >= model.diameter:
            return float("inf")
        pe = pts @ e.R.T + e.t
        return min(np.linalg.norm(pe - (pts @ (g.R @ s["R"]).T + (g.R @ s["t"]).reshape(3) + g.t), axis=1).max()
                   for s in model.syms)

    def proj(R, t):
        h = (K @ (pts @ R.T + t).T)
        return (h[:2] / h[2]).T
    pe = proj(e.R, e.t)
    return min(np.linalg.norm(pe - proj(g.R @ s["R"], (g.R @ s["t"]).reshape(3) + g.t), axis=1).max() for s in model.syms)


def toolkit_reference(ests, gt, models, mm_per_unit=1000.0):
    # load_bop_results: top 100 per image
    im_res = {}
    for r in ests:
        im_res.setdefault((r.scene_id, r.im_id), []).append(r)
    ests = []
    for k in im_res:
        ests += sorted(im_res[k], key=lambda x: x.score, reverse=True)[:100]
    ests_org = {}
    for r in ests:
        ests_org.setdefault((r.scene_id, r.im_id), {}).setdefault(r.obj_id, []).append(r)
    final = {}
    for et in BOP24_ERROR_TYPES:
        per_obj_aps = {}
        for th in et.thresholds:
            errs, matches = [], []
            for key, image in gt.items():
                im_gt = image.instances
                targets = []
                for g in im_gt:
                    if g.obj_id not in targets:
                        targets.append(g.obj_id)
                im_matches = [{"obj_id": g.obj_id, "est_id": -1, "visib": g.visib_fract, "key": key} for g in im_gt]
                for obj_id in targets:
                    obj_ests = ests_org.get(key, {}).get(obj_id, [])
                    srt = sorted(enumerate(obj_ests), key=lambda x: x[1].score, reverse=True)
                    im_errs = []
                    for est_id, e in srt:
                        d = {}
                        for gt_id, g in enumerate(im_gt):
                            if g.obj_id != obj_id:
                                continue
                            raw = _ref_errors(e, g, models[obj_id], et.error)
                            if et.normalization == "diameter":
                                raw = raw / models[obj_id].diameter
                            elif et.normalization == "mm":
                                raw = raw * mm_per_unit
                            else:
                                raw = (640.0 / image.width) * raw
                            d[gt_id] = raw
                        im_errs.append({"key": key, "obj_id": obj_id, "est_id": est_id, "score": e.score, "errors": d})
                    errs += im_errs
                    matched = []
                    for e in sorted(im_errs, key=lambda x: x["score"], reverse=True):
                        best, best_err = -1, th
                        for gt_id, err in e["errors"].items():
                            if gt_id not in matched and err < best_err:
                                best, best_err = gt_id, err
                        if best >= 0:
                            matched.append(best)
                            im_matches[best]["est_id"] = e["est_id"]
                matches += im_matches
            for obj_id in models:
                sig_matched, sig_ignore, n_gt = [], [], 0
                for m in matches:
                    if m["obj_id"] != obj_id:
                        continue
                    sig = (m["key"], obj_id, m["est_id"])
                    if m["visib"] >= 0.1:
                        n_gt += 1
                        if m["est_id"] != -1:
                            sig_matched.append(sig)
                    else:
                        sig_ignore.append(sig)
                if n_gt == 0:
                    continue
                obj_ests = [dict(e, matched=(e["key"], obj_id, e["est_id"]) in sig_matched) for e in errs
                            if e["obj_id"] == obj_id and (e["key"], obj_id, e["est_id"]) not in sig_ignore]
                obj_ests = sorted(obj_ests, key=lambda x: x["score"], reverse=True)
                tp = np.cumsum([e["matched"] for e in obj_ests])
                fp = np.cumsum([not e["matched"] for e in obj_ests])
                rec = tp / float(n_gt)
                with np.errstate(invalid="ignore"):
                    pre = tp / (tp + fp)
                # score.calc_ap, written as there
                i = np.argsort(rec)
                mrec = np.concatenate(([0], np.array(rec)[i], [1]))
                mpre = np.concatenate(([0], np.array(pre)[i], [0]))
                ap = np.mean([np.max(mpre[mrec >= rt]) if np.any(mrec >= rt) else 0.0
                              for rt in np.linspace(0.0, 1.0, 101, endpoint=True)])
                per_obj_aps.setdefault(obj_id, []).append(ap)
        final[et.name] = {o: float(np.mean(v)) for o, v in per_obj_aps.items()}
    return final


def test_matches_toolkit_structured_reference(device):
    rng = np.random.default_rng(11)
    syms_1 = symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 0.5)
    syms_2 = symmetry_transformations({"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]})
    models = {1: EvalModel(FLAT, DIAM, syms_1), 2: EvalModel(FLAT + np.array([0.01, 0, 0.005]), DIAM, syms_2)}
    gt, ests = {}, []
    for im in range(4):
        inst = []
        for _ in range(int(rng.integers(2, 6))):
            t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.8, 1.2)])
            a = rng.uniform(0, 2 * np.pi)
            R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
            inst.append(GTInstance(int(rng.integers(1, 3)), R, t, float(rng.choice([0.05, 0.3, 0.9]))))
        gt[(0, im)] = ImageGT(inst, K, int(rng.choice([640, 2064])))
        for g in inst:
            for _ in range(int(rng.integers(0, 3))):
                noise = rng.normal(size=3) * rng.choice([0.001, 0.004, 0.02])
                b = rng.normal() * 0.1
                Rn = g.R @ np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
                # scores on a coarse grid, so that ties between images occur
                ests.append(PoseEstimate(0, im, g.obj_id, float(rng.integers(1, 6)) / 5, Rn, g.t + noise))
        ests.append(PoseEstimate(0, im, 1, 0.33, I3, np.array([0.0, 0.0, 1.0])))
    want = toolkit_reference(ests, gt, models)
    got = evaluate_bop24(ests, gt, models, device=device)
    assert got["num_estimates"] == len(ests)
    for et in BOP24_ERROR_TYPES:
        for o, ap in want[et.name].items():
            key = {"mssd": "AP_MSSD", "mspd": "AP_MSPD", "mssd_mm": "AP_MSSD_mm"}[et.name]
            assert got["per_object"][o][key] == pytest.approx(ap, abs=1e-12), (et.name, o)
    # and the test is not trivial: some thresholds are passed, some not
    assert 0.0 < got["AP"] < 1.0


def test_device_follows_the_inputs(monkeypatch):
    # numpy inputs are scored on the CPU even where CUDA exists; before, CUDA was picked whenever
    # torch saw it (here a CPU-only torch that claims a GPU: any CUDA tensor would raise)
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    gt = {(0, 0): gt_image((1, T0, 0.9), (1, shifted(0.2), 0.5))}
    ests = [est(0, 1, 0.9, T0), est(0, 1, 0.8, shifted(0.2 + 0.32 * DIAM))]
    s = evaluate_bop24(ests, gt, MODELS)
    # one exact hit, one 0.32-diameter shift of the second GT: of the MSSD thresholds 0.05..0.5,
    # 0.35..0.5 (4) count it, AP 1; the other 6 see recall 1/2 at precision 1 (COCO's 101 points:
    # 51 of them), AP 51/101
    ap_mssd = (4 * 1.0 + 6 * 51 / 101) / 10
    assert s["AP_MSSD"] == pytest.approx(ap_mssd)
    # torch inputs on the CPU, and an explicit device, agree
    models_t = {k: EvalModel(torch.as_tensor(m.pts), m.diameter, m.syms) for k, m in MODELS.items()}
    assert evaluate_bop24(ests, gt, models_t)["AP_MSSD"] == pytest.approx(ap_mssd)
    assert evaluate_bop24(ests, gt, MODELS, device="cpu")["AP_MSSD"] == pytest.approx(ap_mssd)
