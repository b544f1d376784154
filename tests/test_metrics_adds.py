"""ADD-S / ADD(-S) AUC and < 2 cm accuracies against hand-computed integrals."""
import math

import numpy as np
import pytest

from sdt6d_warp.metrics.adds import (InstanceDistances, accuracy_below, add_family_scores, evaluate_add_family,
                                     voc_auc)
from sdt6d_warp.metrics.report import add_family_table

# the float32 accuracy curve of the reference code limits agreement to ~1e-5 percent
TOL = 1e-4


def test_auc_of_known_distance_lists():
    # 0.01 .. 0.10: steps of 0.01 at accuracies 0.1 .. 1.0 -> 0.01 * 5.5 / 0.1 = 55 %
    assert voc_auc([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1]) == pytest.approx(55.0, abs=TOL)
    # perfect poses: the curve is 1 from 0 to 0.1
    assert voc_auc([0.0, 0.0, 0.0]) == pytest.approx(100.0, abs=TOL)
    # 0.02, 0.04, and one beyond 0.1 (dropped): 0.02 * 1/3 + 0.02 * 2/3 + 0.06 * 2/3 = 0.06 -> 60 %
    assert voc_auc([0.04, 0.2, 0.02]) == pytest.approx(60.0, abs=TOL)
    # a missed object (inf) halves the plateau: 0.1 * 0.5 -> 50 %
    assert voc_auc([0.0, math.inf]) == pytest.approx(50.0, abs=TOL)
    assert voc_auc([0.0, float("nan")]) == pytest.approx(50.0, abs=TOL)
    # equal distances: the step is taken at the first of them (accuracy 0.5), as their code does
    assert voc_auc([0.01, 0.01]) == pytest.approx((0.01 * 0.5 + 0.09 * 1.0) * 1000, abs=TOL)
    assert voc_auc([0.5, 0.2]) == 0.0
    assert math.isnan(voc_auc([]))


def test_accuracy_below_two_centimetres():
    assert accuracy_below([0.01, 0.019, 0.02, 0.5, math.inf]) == pytest.approx(40.0)
    assert accuracy_below([0.001]) == 100.0


def test_add_s_for_symmetric_classes_only():
    recs = [InstanceDistances(13, add=0.05, adds=0.005),   # symmetric (bowl): ADD(-S) = ADD-S
            InstanceDistances(1, add=0.05, adds=0.005)]    # not symmetric: ADD(-S) = ADD
    s = add_family_scores(recs)
    assert s["per_class"][13]["ADD(-S)_<2cm"] == 100.0
    assert s["per_class"][1]["ADD(-S)_<2cm"] == 0.0
    assert s["per_class"][1]["ADD-S_<2cm"] == 100.0
    # pooled over both instances (PVN3D's ALL): one of two under 2 cm for ADD(-S)
    assert s["ALL"]["ADD(-S)_<2cm"] == 50.0 and s["ALL"]["count"] == 2
    # ADD-S AUC of 0.005 twice: 0.005 at 0.5, then 0.095 at 1 -> 97.5 %
    assert s["ALL"]["ADD-S_AUC"] == pytest.approx((0.005 * 0.5 + 0.095) * 1000, abs=TOL)
    # another symmetric set is honoured
    assert add_family_scores(recs, symmetric_cls_ids=[1])["per_class"][1]["ADD(-S)_<2cm"] == 100.0


def test_evaluate_add_family_distances_and_misses(device):
    s = 0.01
    cube = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)])
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.0, 0.0, 0.7])
    pairs = [
        (13, np.eye(3), t, quarter, t),          # symmetric class turned onto itself: ADD-S 0, ADD 2 s
        (2, np.eye(3), t, np.eye(3), t + [0.003, 0.004, 0.0]),   # shifted 5 mm
        (2, np.eye(3), t, None, None),           # missed
    ]
    out = evaluate_add_family(pairs, {13: cube, 2: cube}, device=device)
    r = out["records"]
    assert r[0]["adds"] == pytest.approx(0.0, abs=1e-12) and r[0]["add"] == pytest.approx(2 * s, abs=1e-12)
    assert r[1]["add"] == pytest.approx(0.005, abs=1e-12)
    assert math.isinf(r[2]["add"]) and math.isinf(r[2]["adds"])
    assert out["per_class"][13]["ADD(-S)_AUC"] == pytest.approx(100.0, abs=TOL)
    # class 2: 5 mm and a miss; the step sum takes each step's accuracy from its right end:
    # (0.005 * 0.5 + 0.095 * 0.5) / 0.1 = 50 %
    assert out["per_class"][2]["ADD(-S)_AUC"] == pytest.approx((0.005 * 0.5 + 0.095 * 0.5) * 1000, abs=TOL)
    assert out["per_class"][2]["ADD(-S)_<2cm"] == 50.0
    table = add_family_table({"class 2": out["per_class"][2], "ALL": out["ALL"]})
    assert "ADD-S AUC" in table and "50.0" in table


def test_device_follows_the_inputs(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # numpy inputs stay on the CPU
    cube = np.array([[x, y, z] for x in (-0.01, 0.01) for y in (-0.01, 0.01) for z in (-0.01, 0.01)])
    t = np.array([0.0, 0.0, 0.7])
    out = evaluate_add_family([(2, np.eye(3), t, np.eye(3), t + [0.003, 0.004, 0.0])], {2: cube})
    assert out["records"][0]["add"] == pytest.approx(0.005, abs=1e-12)
    out = evaluate_add_family([(2, torch.eye(3), torch.as_tensor(t), torch.eye(3), torch.as_tensor(t + [0.0, 0.0, 0.002]))],
                              {2: torch.as_tensor(cube)})
    assert out["records"][0]["adds"] == pytest.approx(0.002, abs=1e-12)
