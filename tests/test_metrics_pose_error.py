"""Pose errors against hand-computed cases and against dense loop references of the toolkit formulas."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from sdt6d_warp.data.symmetry import symmetry_transformations
from sdt6d_warp.metrics.pose_error import (add, add_batch, adi, adi_batch, mspd, mspd_batch, mssd,
                                           mssd_batch)

CUBE = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
I3 = np.eye(3)
ZERO = np.zeros((3, 1))


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ---------------------------------------------------------------- dense references (toolkit formulas, loops)

def ref_mssd(Re, te, Rg, tg, pts, syms):
    est = pts @ Re.T + te.reshape(1, 3)
    out = []
    for s in syms:
        gt = pts @ (Rg @ s["R"]).T + (Rg @ s["t"].reshape(3, 1) + tg.reshape(3, 1)).reshape(1, 3)
        out.append(np.linalg.norm(est - gt, axis=1).max())
    return min(out)


def ref_project(pts, K, R, t):
    P = K @ np.hstack((R, t.reshape(3, 1)))
    h = P @ np.hstack((pts, np.ones((len(pts), 1)))).T
    return (h[:2] / h[2]).T


def ref_mspd(Re, te, Rg, tg, K, pts, syms):
    est = ref_project(pts, K, Re, te)
    return min(np.linalg.norm(est - ref_project(pts, K, Rg @ s["R"], Rg @ s["t"].reshape(3, 1) + tg.reshape(3, 1)),
                              axis=1).max() for s in syms)


def ref_adi(Re, te, Rg, tg, pts):
    est = pts @ Re.T + te.reshape(1, 3)
    gt = pts @ Rg.T + tg.reshape(1, 3)
    d, _ = cKDTree(est).query(gt, k=1)
    return d.mean()


# ---------------------------------------------------------------- hand-computed cases

def test_quarter_turn_of_a_cube():
    # every corner (x, y, z) -> (-y, x, z) moves by sqrt(2 (x^2 + y^2)) = 2
    Re = rot_z(math.pi / 2)
    assert mssd(Re, ZERO, I3, ZERO, CUBE, [{"R": I3, "t": ZERO}]) == pytest.approx(2.0, abs=1e-12)
    assert add(Re, ZERO, I3, ZERO, CUBE) == pytest.approx(2.0, abs=1e-12)
    # the cube maps onto itself: nearest-point distance is zero (both neighbour searches)
    assert adi(Re, ZERO, I3, ZERO, CUBE) == pytest.approx(0.0, abs=1e-12)
    assert adi_batch(Re, ZERO, I3, ZERO, CUBE, method="matmul")[0] == pytest.approx(0.0, abs=1e-12)
    # with the quarter turn as a discrete symmetry MSSD is zero too
    syms = symmetry_transformations({"symmetries_discrete": [np.eye(4).reshape(-1).tolist(),
                                                             np.block([[rot_z(math.pi / 2), np.zeros((3, 1))],
                                                                       [np.zeros((1, 3)), np.ones((1, 1))]]).reshape(-1).tolist()]})
    assert mssd(Re, ZERO, I3, ZERO, CUBE, syms) == pytest.approx(0.0, abs=1e-12)


def test_pure_translation():
    t = np.array([[0.3], [0.4], [0.0]])
    syms = symmetry_transformations({})
    assert mssd(I3, t, I3, ZERO, CUBE, syms) == pytest.approx(0.5, abs=1e-12)
    assert add(I3, t, I3, ZERO, CUBE) == pytest.approx(0.5, abs=1e-12)


def test_adi_two_points_by_hand():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # estimate shifted by 0.25: each GT point's nearest estimated point is 0.25 away
    assert adi(I3, np.array([0.25, 0, 0]), I3, np.zeros(3), pts) == pytest.approx(0.25, abs=1e-12)
    # shifted by 0.75: GT (0,0,0) -> 0.75, GT (1,0,0) -> 0.25 (to the shifted first point)
    assert adi(I3, np.array([0.75, 0, 0]), I3, np.zeros(3), pts) == pytest.approx(0.5, abs=1e-12)
    assert add(I3, np.array([0.75, 0, 0]), I3, np.zeros(3), pts) == pytest.approx(0.75, abs=1e-12)


def ring(n=8, radius=1.0, centre=(0.0, 0.0, 0.0)):
    a = 2 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], axis=1) + np.asarray(centre)


def test_continuous_symmetry_discretisation():
    syms = symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert len(syms) == 315
    pts = ring()
    step = 2 * math.pi / 315
    # a rotation onto one of the discretised angles costs nothing
    assert mssd(rot_z(10 * step), ZERO, I3, ZERO, pts, syms) == pytest.approx(0.0, abs=1e-12)
    # half-way between two: the chord of half a step, 2 sin(step / 4) at radius 1
    assert mssd(rot_z(10.5 * step), ZERO, I3, ZERO, pts, syms) == pytest.approx(2 * math.sin(step / 4), rel=1e-9)
    # without the symmetry the same pose costs the full chord 2 sin(angle / 2)
    assert mssd(rot_z(10.5 * step), ZERO, I3, ZERO, pts, [{"R": I3, "t": ZERO}]) == pytest.approx(
        2 * math.sin(10.5 * step / 2), rel=1e-12)


def test_continuous_symmetry_about_an_offset_axis():
    centre = (5.0, 0.0, 0.0)
    syms = symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": list(centre)}]},
                                    max_sym_disc_step=math.pi / 4)   # 4 quarter turns
    pts = ring(centre=centre)
    # the estimate turns the ring a quarter about its own axis (x = 5, y = 0)
    R = rot_z(math.pi / 2)
    c = np.array(centre).reshape(3, 1)
    t = -R @ c + c
    assert mssd(R, t, I3, ZERO, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert mssd(R, t, I3, ZERO, pts, [{"R": I3, "t": ZERO}]) == pytest.approx(math.sqrt(2.0), rel=1e-12)


def test_mspd_by_hand():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    flat = np.array([[0.1, 0.0, 0.0], [-0.1, 0.05, 0.0], [0.0, -0.1, 0.0]])   # all at depth 2 below
    tg = np.array([[0.0], [0.0], [2.0]])
    te = tg + np.array([[0.01], [0.0], [0.0]])
    syms = symmetry_transformations({})
    # every projection moves by f dx / z = 500 * 0.01 / 2 = 2.5 px
    assert mspd(I3, te, I3, tg, K, flat, syms) == pytest.approx(2.5, rel=1e-12)
    assert mspd(I3, tg, I3, tg, K, flat, syms) == pytest.approx(0.0, abs=1e-12)


def test_mssd_early_out():
    Re = np.stack([I3, I3, I3])
    te = np.array([[2.0, 0, 0], [1.9, 0, 0], [0.0, 2.0, 0.0]])
    Rg = np.stack([I3, I3, I3])
    tg = np.zeros((3, 3))
    e = mssd_batch(Re, te, Rg, tg, CUBE, None, early_out_diameter=2.0)
    assert math.isinf(e[0]) and math.isinf(e[2])           # |dt| >= diameter
    assert e[1] == pytest.approx(1.9, abs=1e-12)
    # without the early-out the same pairs have their finite errors
    np.testing.assert_allclose(mssd_batch(Re, te, Rg, tg, CUBE, None), [2.0, 1.9, 2.0], atol=1e-12)


# ---------------------------------------------------------------- batched against the dense references

def _random_case(rng, B, n):
    pts = rng.normal(size=(n, 3)) * np.array([0.05, 0.03, 0.02])
    Rg = np.stack([random_rotation(rng) for _ in range(B)])
    tg = rng.normal(size=(B, 3)) * 0.1 + np.array([0.0, 0.0, 0.8])
    Re = np.stack([random_rotation(rng) if k % 3 == 0 else Rg[k] @ rot_z(rng.normal() * 0.2) for k in range(B)])
    te = tg + rng.normal(size=(B, 3)) * 0.01
    return pts, Re, te, Rg, tg


@pytest.mark.parametrize("chunk_elems", [1 << 25, 97])
def test_batched_match_references(device, chunk_elems):
    rng = np.random.default_rng(3)
    B, n = 7, 40
    pts, Re, te, Rg, tg = _random_case(rng, B, n)
    syms = symmetry_transformations({"symmetries_discrete": [[-1, 0, 0, 0.01, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
                                     "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0.002, 0, 0]}]},
                                    max_sym_disc_step=0.3)
    K = np.array([[600.0, 0, 320.0], [0, 610.0, 250.0], [0, 0, 1.0]])
    T = lambda a: torch.as_tensor(a, device=device)
    got = {
        "mssd": mssd_batch(T(Re), T(te), T(Rg), T(tg), T(pts), syms, chunk_elems=chunk_elems).cpu().numpy(),
        "mspd": mspd_batch(T(Re), T(te), T(Rg), T(tg), T(K), T(pts), syms, chunk_elems=chunk_elems).cpu().numpy(),
        "add": add_batch(T(Re), T(te), T(Rg), T(tg), T(pts), chunk_elems=chunk_elems).cpu().numpy(),
        "adi": adi_batch(T(Re), T(te), T(Rg), T(tg), T(pts), chunk_elems=chunk_elems).cpu().numpy(),
        "adi_matmul": adi_batch(T(Re), T(te), T(Rg), T(tg), T(pts), chunk_elems=chunk_elems,
                                method="matmul").cpu().numpy(),
        "adi_kdtree": adi_batch(T(Re), T(te), T(Rg), T(tg), T(pts), method="kdtree").cpu().numpy(),
    }
    want = {
        "mssd": [ref_mssd(Re[k], te[k], Rg[k], tg[k], pts, syms) for k in range(B)],
        "mspd": [ref_mspd(Re[k], te[k], Rg[k], tg[k], K, pts, syms) for k in range(B)],
        "add": [np.linalg.norm(pts @ Re[k].T + te[k] - pts @ Rg[k].T - tg[k], axis=1).mean() for k in range(B)],
        "adi": [ref_adi(Re[k], te[k], Rg[k], tg[k], pts) for k in range(B)],
    }
    want["adi_matmul"] = want["adi_kdtree"] = want["adi"]
    for name in got:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-10, atol=1e-12, err_msg=name)


def test_float32_close_to_float64(device):
    rng = np.random.default_rng(5)
    pts, Re, te, Rg, tg = _random_case(rng, 5, 30)
    syms = symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 0.1)
    T = lambda a: torch.as_tensor(a, device=device)
    e64 = mssd_batch(T(Re), T(te), T(Rg), T(tg), T(pts), syms).cpu().numpy()
    e32 = mssd_batch(T(Re), T(te), T(Rg), T(tg), T(pts), syms, dtype=torch.float32).cpu().numpy()
    np.testing.assert_allclose(e32, e64, rtol=1e-4, atol=1e-6)


def test_output_kind_follows_input():
    rng = np.random.default_rng(1)
    pts, Re, te, Rg, tg = _random_case(rng, 3, 10)
    assert isinstance(add_batch(Re, te, Rg, tg, pts), np.ndarray)
    assert isinstance(add_batch(torch.as_tensor(Re), te, Rg, tg, pts), torch.Tensor)
    assert isinstance(mssd(Re[0], te[0], Rg[0], tg[0], pts, [{"R": I3, "t": ZERO}]), float)


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="R_est"):
        add_batch(np.zeros((2, 3)), np.zeros(3), I3, np.zeros(3), CUBE)
    with pytest.raises(ValueError, match="t_gt"):
        add(I3, np.zeros(3), I3, np.zeros(2), CUBE)
    with pytest.raises(ValueError, match="pts"):
        add(I3, np.zeros(3), I3, np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="K"):
        mspd(I3, np.ones(3), I3, np.ones(3), np.eye(2), CUBE, [{"R": I3, "t": ZERO}])
    with pytest.raises(ValueError, match="syms"):
        mssd(I3, np.zeros(3), I3, np.zeros(3), CUBE, [])
