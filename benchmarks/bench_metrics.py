"""Benchmark of the batched pose errors (sdt6d_warp.metrics.pose_error) against the BOP toolkit's loops.

The anchor is the BOP toolkit's own algorithm as bop_toolkit_lib.pose_error writes it: one pose
pair at a time, a numpy loop over the symmetry transformations (MSSD, MSPD), and scipy's cKDTree
for ADD-S. The toolkit itself is installed from its repository, not a package index, so the
anchor here is that per-pose formula, transcribed; both sides' errors are compared and the
largest difference printed.

Scene: an IPD-like evaluation load: B estimate/GT pairs of one object with n model points
(models_eval density), a continuous symmetry (315 rotations at max_sym_disc_step 0.01) or none.

Usage: python benchmarks/bench_metrics.py --device cpu|cuda:0 [--pairs B] [--points n] [--repeats R]
torch is limited to --threads (default 1) on the CPU, like numpy's single-threaded loops.
CUDA times are synchronised around each region; medians of --repeats runs after a warm-up.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from sdt6d_warp.data.symmetry import symmetry_transformations
from sdt6d_warp.metrics.pose_error import adi_batch, mspd_batch, mssd_batch
from _common import device_name  # noqa: E402


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


# ---- anchor: the toolkit's per-pose formulas
def toolkit_mssd(Re, te, Rg, tg, pts, syms):
    est = (Re @ pts.T + te.reshape(3, 1)).T
    return min(np.linalg.norm(est - ((Rg @ s["R"]) @ pts.T + Rg @ s["t"] + tg.reshape(3, 1)).T, axis=1).max() for s in syms)


def toolkit_mspd(Re, te, Rg, tg, K, pts, syms):
    def proj(R, t):
        P = K @ np.hstack((R, t.reshape(3, 1)))
        h = P @ np.hstack((pts, np.ones((len(pts), 1)))).T
        h /= h[2]
        return h[:2].T
    pe = proj(Re, te)
    return min(np.linalg.norm(pe - proj(Rg @ s["R"], Rg @ s["t"] + tg.reshape(3, 1)), axis=1).max() for s in syms)


def toolkit_adi(Re, te, Rg, tg, pts):
    d, _ = cKDTree((Re @ pts.T + te.reshape(3, 1)).T).query((Rg @ pts.T + tg.reshape(3, 1)).T, k=1)
    return d.mean()


def timed(fn, device, repeats):
    fn()
    out = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        r = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        out.append(time.perf_counter() - t0)
    return statistics.median(out), r


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--anchor-pairs", type=int, default=None,
                    help="pairs timed for the per-pose anchor (scaled to --pairs); default: all")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    B, n = args.pairs, args.points
    pts = rng.normal(size=(n, 3)) * np.array([0.04, 0.03, 0.01])
    Rg = random_rotations(rng, B)
    tg = rng.uniform([-0.2, -0.2, 0.8], [0.2, 0.2, 1.2], (B, 3))
    Re = Rg @ random_rotations(rng, B)   # arbitrary rotations: no early agreement to exploit
    te = tg + rng.normal(size=(B, 3)) * 0.01
    K = np.array([[1750.0, 0, 1032.0], [0, 1750.0, 772.0], [0, 0, 1.0]])
    dev = args.device
    T = lambda a: torch.as_tensor(a, device=dev)
    nA = min(B, args.anchor_pairs or B)
    print(f"device: {device_name(dev)}; torch threads {args.threads}; pairs {B}, model points {n}")
    print(f"{'error':28s} {'this project':>14s} {'toolkit loops':>14s} {'speed-up':>9s} {'max |diff|':>11s}")
    for label, info in (("no symmetry", {}),
                        ("continuous (315 rotations)", {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})):
        syms = symmetry_transformations(info, 0.01)
        cases = [
            ("MSSD, " + label, lambda: mssd_batch(T(Re), T(te), T(Rg), T(tg), T(pts), syms).cpu().numpy(),
             lambda: np.array([toolkit_mssd(Re[k], te[k], Rg[k], tg[k], pts, syms) for k in range(nA)])),
            ("MSPD, " + label, lambda: mspd_batch(T(Re), T(te), T(Rg), T(tg), T(K), T(pts), syms).cpu().numpy(),
             lambda: np.array([toolkit_mspd(Re[k], te[k], Rg[k], tg[k], K, pts, syms) for k in range(nA)])),
        ]
        if not info:
            cases.append(("ADD-S", lambda: adi_batch(T(Re), T(te), T(Rg), T(tg), T(pts)).cpu().numpy(),
                          lambda: np.array([toolkit_adi(Re[k], te[k], Rg[k], tg[k], pts) for k in range(nA)])))
        for name, ours, anchor in cases:
            t_ours, e_ours = timed(ours, dev, args.repeats)
            t_anchor, e_anchor = timed(anchor, "cpu", max(1, args.repeats if nA == B else 1))
            t_anchor *= B / nA
            diff = float(np.max(np.abs(e_ours[:nA] - e_anchor)))
            print(f"{name:28s} {t_ours * 1e3:11.1f} ms {t_anchor * 1e3:11.1f} ms {t_anchor / t_ours:8.1f}x {diff:11.2e}")


if __name__ == "__main__":
    main()
