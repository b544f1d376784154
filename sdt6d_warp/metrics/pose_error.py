"""Pose error functions of the BOP toolkit (MSSD, MSPD, ADD, ADD-S), single and batched.

Two layers:

* `mssd`, `mspd`, `add`, `adi` take exactly the arguments of `bop_toolkit_lib.pose_error`, in its
  order: a 3x3 rotation and a 3x1 (or 3-vector) translation for the estimate and the ground
  truth, the model points (n, 3), the intrinsics K for MSPD and the symmetry list
  [{'R', 't'}, ...] of `sdt6d_warp.data.symmetry.symmetry_transformations` for MSSD/MSPD. They
  return a Python float.
* `*_batch` take stacks of B pose pairs (R (B, 3, 3), t (B, 3) or (B, 3, 1)) against one object
  model and return B errors, computed with torch in float64 by default, on the device of the
  inputs (or `device=`). Work is split into chunks of at most `chunk_elems` scalars per
  intermediate tensor (by default small on the CPU, where cache-sized chunks run fastest, and
  large on CUDA), so 315-element symmetry sets and dense models fit in bounded memory.

Definitions (x: model points, (R_e, t_e) estimate, (R_g, t_g) ground truth, S the symmetries):
  MSSD = min_S max_x |(R_e x + t_e) - (R_g (R_s x + t_s) + t_g)|
  MSPD = the same with both sides projected by K (pixels)
  ADD  = mean_x |(R_e x + t_e) - (R_g x + t_g)|
  ADD-S (adi) = mean over ground-truth points of the distance to the nearest estimated point
        (the toolkit's and PoseCNN's direction: query the GT points against the estimate).

The functions are unit-agnostic: lengths come out in the units the points and translations went
in (MSPD in pixels). The toolkit's early-out (MSSD infinite when |t_e - t_g| >= diameter) is an
evaluator rule, offered here by `mssd_batch(..., early_out_diameter=d)`; the single `mssd` never
applies it, like the toolkit's function.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

__all__ = ["mssd", "mspd", "add", "adi", "mssd_batch", "mspd_batch", "add_batch", "adi_batch",
           "DEFAULT_CHUNK_ELEMS"]

# Upper bound on the scalars held by one intermediate tensor. None picks per device: on the CPU
# small cache-sized chunks are about 3x faster than large ones (measured, 315 symmetries x 1000
# points); on CUDA large chunks (float64: 256 MiB) keep the launch count low.
DEFAULT_CHUNK_ELEMS = None
CPU_CHUNK_ELEMS = 1 << 16
CUDA_CHUNK_ELEMS = 1 << 25


def _chunk_limit(chunk_elems, device: torch.device) -> int:
    if chunk_elems is not None:
        if int(chunk_elems) < 1:
            raise ValueError(f"chunk_elems: expected a positive number of elements, got {chunk_elems}")
        return int(chunk_elems)
    return CUDA_CHUNK_ELEMS if device.type == "cuda" else CPU_CHUNK_ELEMS


# ----------------------------------------------------------------------------- input handling

def _tensor(x: Any, name: str, dtype: torch.dtype, device: torch.device | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name}: expected an array of numbers, got {type(x).__name__} ({e})") from None
    return t.to(device=device if device is not None else t.device, dtype=dtype)


def _poses(R: Any, t: Any, which: str, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    Rt = _tensor(R, f"R_{which}", dtype, device)
    tt = _tensor(t, f"t_{which}", dtype, device)
    if Rt.ndim == 2:
        Rt = Rt[None]
    if Rt.ndim != 3 or Rt.shape[1:] != (3, 3):
        raise ValueError(f"R_{which}: expected (B, 3, 3) rotations, got shape {tuple(Rt.shape)}")
    B = Rt.shape[0]
    if tt.numel() == 3 * B:
        tt = tt.reshape(B, 3)
    else:
        raise ValueError(f"t_{which}: expected {B} translations of 3 values ((B, 3) or (B, 3, 1)), got shape {tuple(tt.shape)}")
    return Rt, tt


def _pose_pairs(R_est, t_est, R_gt, t_gt, dtype, device):
    R_e, t_e = _poses(R_est, t_est, "est", dtype, device)
    R_g, t_g = _poses(R_gt, t_gt, "gt", dtype, device)
    if R_e.shape[0] != R_g.shape[0]:
        raise ValueError(f"R_est/R_gt: expected the same number of poses, got {R_e.shape[0]} and {R_g.shape[0]}")
    return R_e, t_e, R_g, t_g


def _points(pts: Any, dtype, device) -> torch.Tensor:
    p = _tensor(pts, "pts", dtype, device)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"pts: expected (n, 3) model points with n >= 1, got shape {tuple(p.shape)}")
    return p


def _symmetries(syms: Any, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, 3, 3), (S, 3) from a toolkit-style list of {'R', 't'} or an (R, t) pair of stacks."""
    if syms is None:
        return (torch.eye(3, dtype=dtype, device=device)[None], torch.zeros(1, 3, dtype=dtype, device=device))
    if isinstance(syms, tuple) and len(syms) == 2 and not isinstance(syms[0], Mapping):
        Rs = _tensor(syms[0], "syms[0] (rotations)", dtype, device)
        ts = _tensor(syms[1], "syms[1] (translations)", dtype, device)
    else:
        if len(syms) == 0:
            raise ValueError("syms: expected at least one transformation (the identity)")
        try:
            Rs = _tensor(np.stack([np.asarray(s["R"], dtype=np.float64).reshape(3, 3) for s in syms]), "syms R", dtype, device)
            ts = _tensor(np.stack([np.asarray(s["t"], dtype=np.float64).reshape(3) for s in syms]), "syms t", dtype, device)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"syms: expected a list of {{'R': 3x3, 't': 3x1}} transformations ({e})") from None
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or ts.reshape(-1).numel() != 3 * Rs.shape[0]:
        raise ValueError(f"syms: expected (S, 3, 3) rotations and (S, 3) translations, got {tuple(Rs.shape)} and {tuple(ts.shape)}")
    return Rs, ts.reshape(-1, 3)


def _intrinsics(K: Any, B: int, dtype, device) -> torch.Tensor:
    Kt = _tensor(K, "K", dtype, device)
    if Kt.shape == (3, 3):
        return Kt[None].expand(B, 3, 3)
    if Kt.shape == (B, 3, 3):
        return Kt
    raise ValueError(f"K: expected a 3x3 intrinsic matrix or one per pose ({B}, 3, 3), got shape {tuple(Kt.shape)}")


def pick_device(device, *xs) -> torch.device:
    """The project's device rule: `device` when given, else the device of the first torch tensor
    among `xs`, else the CPU (numpy inputs live there); never CUDA just because it exists."""
    if device is not None:
        return torch.device(device)
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _out(result: torch.Tensor, like: Any):
    """Errors as the caller's kind: a tensor for tensor inputs, a numpy array otherwise."""
    return result if isinstance(like, torch.Tensor) else result.cpu().numpy()


def _chunk(total: int, per_item: int, chunk_elems: int) -> int:
    return max(1, min(total, chunk_elems // max(1, per_item)))


# ----------------------------------------------------------------------------- batched kernels

def _sym_min_max(R_e, t_e, R_g, t_g, pts, Rs, ts, K, chunk_elems) -> torch.Tensor:
    """Core of MSSD (K None) and MSPD (K given): (B,) errors, chunked over poses, symmetries, points.

    Points are kept coordinate-major ((..., 3, n)) so that the per-point reductions run over
    contiguous memory; squared distances are maximised and the square root taken once at the
    end (sqrt is monotone, so the maximum is the same number).
    """
    B, n, S = R_e.shape[0], pts.shape[0], Rs.shape[0]
    out = torch.empty(B, dtype=pts.dtype, device=pts.device)
    if B == 0:
        return out
    x_t = pts.T.contiguous()                                               # (3, n)
    # split the symmetries first and the points only when a single symmetry's points overflow
    n_chunk = _chunk(n, 6, chunk_elems)
    s_chunk = _chunk(S, 6 * n_chunk, chunk_elems)
    b_chunk = _chunk(B, 6 * n_chunk * s_chunk, chunk_elems)
    for b0 in range(0, B, b_chunk):
        b1 = min(B, b0 + b_chunk)
        b = b1 - b0
        Re, te, Rg, tg = R_e[b0:b1], t_e[b0:b1], R_g[b0:b1], t_g[b0:b1]
        # ground-truth poses composed with each symmetry, as the toolkit: R_g R_s, R_g t_s + t_g
        R_gs = torch.matmul(Rg[:, None], Rs[None])                             # (b, S, 3, 3)
        t_gs = torch.matmul(Rg[:, None], ts[None, :, :, None])[..., 0] + tg[:, None, :]   # (b, S, 3)
        if K is not None:
            # K (R x + t) = (K R) x + K t: the intrinsics folded into the poses, so that each chunk
            # is one plain matrix product with the points
            Kb = K[b0:b1]
            Re, te = torch.matmul(Kb, Re), torch.matmul(Kb, te[..., None])[..., 0]
            R_gs, t_gs = torch.matmul(Kb[:, None], R_gs), torch.matmul(Kb[:, None], t_gs[..., None])[..., 0]
        best = torch.full((b,), float("inf"), dtype=pts.dtype, device=pts.device)
        for s0 in range(0, S, s_chunk):
            s1 = min(S, s0 + s_chunk)
            A = R_gs[:, s0:s1].reshape(-1, 3)                                      # (b s 3, 3)
            worst = torch.zeros((b, s1 - s0), dtype=pts.dtype, device=pts.device)
            for n0 in range(0, n, n_chunk):
                x = x_t[:, n0:n0 + n_chunk]                                        # (3, m)
                m = x.shape[1]
                est = (Re.reshape(-1, 3) @ x).view(b, 3, m) + te[:, :, None]       # (b, 3, m)
                gt = (A @ x).view(b, s1 - s0, 3, m) + t_gs[:, s0:s1, :, None]      # (b, s, 3, m)
                if K is not None:
                    est = est[:, :2] / est[:, 2:3]
                    gt = gt[:, :, :2] / gt[:, :, 2:3]
                d2 = (gt - est[:, None]).square_().sum(dim=2)                     # (b, s, m)
                worst = torch.maximum(worst, d2.amax(dim=-1))
            best = torch.minimum(best, worst.amin(dim=-1))
        out[b0:b1] = best.sqrt()
    return out


def mssd_batch(R_est, t_est, R_gt, t_gt, pts, syms=None, *, early_out_diameter: float | None = None,
               device=None, dtype: torch.dtype = torch.float64, chunk_elems: int | None = DEFAULT_CHUNK_ELEMS):
    """MSSD of B pose pairs against one model; (B,) errors in the units of pts and t.

    early_out_diameter: when given, pairs with |t_est - t_gt| >= diameter get +inf without being
    evaluated (the BOP evaluator's rule; the diameter in the same units).
    """
    dev = pick_device(device, R_est, pts)
    R_e, t_e, R_g, t_g = _pose_pairs(R_est, t_est, R_gt, t_gt, dtype, dev)
    x = _points(pts, dtype, dev)
    Rs, ts = _symmetries(syms, dtype, dev)
    chunk_elems = _chunk_limit(chunk_elems, dev)
    out = torch.full((R_e.shape[0],), float("inf"), dtype=dtype, device=dev)
    if early_out_diameter is None:
        keep = torch.arange(R_e.shape[0], device=dev)
    else:
        keep = torch.nonzero(torch.linalg.vector_norm(t_e - t_g, dim=1) < float(early_out_diameter)).reshape(-1)
    if keep.numel():
        out[keep] = _sym_min_max(R_e[keep], t_e[keep], R_g[keep], t_g[keep], x, Rs, ts, None, chunk_elems)
    return _out(out, R_est)


def mspd_batch(R_est, t_est, R_gt, t_gt, K, pts, syms=None, *, device=None, dtype: torch.dtype = torch.float64,
               chunk_elems: int | None = DEFAULT_CHUNK_ELEMS):
    """MSPD of B pose pairs against one model; (B,) errors in pixels. K: (3, 3) or (B, 3, 3)."""
    dev = pick_device(device, R_est, pts)
    R_e, t_e, R_g, t_g = _pose_pairs(R_est, t_est, R_gt, t_gt, dtype, dev)
    Kb = _intrinsics(K, R_e.shape[0], dtype, dev)
    x = _points(pts, dtype, dev)
    Rs, ts = _symmetries(syms, dtype, dev)
    chunk_elems = _chunk_limit(chunk_elems, dev)
    if R_e.shape[0] == 0:
        return _out(torch.empty(0, dtype=dtype, device=dev), R_est)
    return _out(_sym_min_max(R_e, t_e, R_g, t_g, x, Rs, ts, Kb, chunk_elems), R_est)


def add_batch(R_est, t_est, R_gt, t_gt, pts, *, device=None, dtype: torch.dtype = torch.float64,
              chunk_elems: int | None = DEFAULT_CHUNK_ELEMS):
    """ADD of B pose pairs against one model; (B,) mean point distances."""
    dev = pick_device(device, R_est, pts)
    R_e, t_e, R_g, t_g = _pose_pairs(R_est, t_est, R_gt, t_gt, dtype, dev)
    x = _points(pts, dtype, dev)
    B, n = R_e.shape[0], x.shape[0]
    chunk_elems = _chunk_limit(chunk_elems, dev)
    out = torch.empty(B, dtype=dtype, device=dev)
    b_chunk = _chunk(B, 6 * n, chunk_elems)
    for b0 in range(0, B, b_chunk):
        sl = slice(b0, b0 + b_chunk)
        est = x @ R_e[sl].transpose(1, 2) + t_e[sl, None, :]
        gt = x @ R_g[sl].transpose(1, 2) + t_g[sl, None, :]
        out[sl] = torch.linalg.vector_norm(est - gt, dim=-1).mean(dim=-1)
    return _out(out, R_est)


def adi_batch(R_est, t_est, R_gt, t_gt, pts, *, device=None, dtype: torch.dtype = torch.float64,
              chunk_elems: int | None = DEFAULT_CHUNK_ELEMS, method: str = "auto"):
    """ADD-S of B pose pairs against one model; (B,) mean nearest-neighbour distances GT -> estimate.

    method 'matmul' (the default on CUDA): the nearest estimated point of each GT point is found
    by a matrix product (|e|^2 - 2 g.e, chunked over poses and GT points; both point sets first
    shifted by -t_gt so the values stay small), and its distance then recomputed exactly from the
    coordinates, so that identical poses give exactly 0. The product's rounding can only pick a
    neighbour whose squared distance ties the nearest to ~1e-16 of the squared object size.
    method 'kdtree' (the default on the CPU, where it is several times faster): scipy's cKDTree
    per pose, the toolkit's own method.
    """
    if method not in ("auto", "matmul", "kdtree"):
        raise ValueError(f"method: expected 'auto', 'matmul' or 'kdtree', got {method!r}")
    if method == "kdtree" or (method == "auto" and pick_device(device, R_est, pts).type == "cpu" and _cKDTree() is not None):
        return _adi_kdtree(R_est, t_est, R_gt, t_gt, pts, dtype)
    dev = pick_device(device, R_est, pts)
    R_e, t_e, R_g, t_g = _pose_pairs(R_est, t_est, R_gt, t_gt, dtype, dev)
    x = _points(pts, dtype, dev)
    B, n = R_e.shape[0], x.shape[0]
    chunk_elems = _chunk_limit(chunk_elems, dev)
    out = torch.empty(B, dtype=dtype, device=dev)
    m_chunk = _chunk(n, 2 * n, chunk_elems)
    b_chunk = _chunk(B, 2 * m_chunk * n, chunk_elems)
    for b0 in range(0, B, b_chunk):
        sl = slice(b0, b0 + b_chunk)
        est = x @ R_e[sl].transpose(1, 2) + (t_e[sl] - t_g[sl])[:, None, :]   # (b, n, 3), GT origin
        gt = x @ R_g[sl].transpose(1, 2)
        est_sq = est.square().sum(dim=-1)                                      # (b, n)
        total = torch.zeros(est.shape[0], dtype=dtype, device=dev)
        for m0 in range(0, n, m_chunk):
            g = gt[:, m0:m0 + m_chunk]                                         # (b, m, 3)
            score = torch.baddbmm(est_sq[:, None, :], g, est.transpose(1, 2), alpha=-2.0)   # (b, m, n)
            nn = torch.gather(est, 1, score.argmin(dim=-1)[..., None].expand(-1, -1, 3))  # (b, m, 3)
            total += torch.linalg.vector_norm(g - nn, dim=-1).sum(dim=-1)
        out[sl] = total / n
    return out if isinstance(R_est, torch.Tensor) else out.cpu().numpy()


def _cKDTree():
    try:
        from scipy.spatial import cKDTree
    except ImportError:     # scipy comes with scikit-learn; without it the matmul path serves
        return None
    return cKDTree


def _adi_kdtree(R_est, t_est, R_gt, t_gt, pts, dtype):
    tree_cls = _cKDTree()
    if tree_cls is None:
        raise ImportError("adi_batch(method='kdtree') needs scipy")
    cpu = torch.device("cpu")
    R_e, t_e, R_g, t_g = _pose_pairs(R_est, t_est, R_gt, t_gt, torch.float64, cpu)
    x = _points(pts, torch.float64, cpu).numpy()
    Re, te, Rg, tg = (a.numpy() for a in (R_e, t_e, R_g, t_g))
    out = np.empty(Re.shape[0])
    for k in range(Re.shape[0]):
        dist, _ = tree_cls(x @ Re[k].T + te[k]).query(x @ Rg[k].T + tg[k], k=1)
        out[k] = dist.mean()
    res = torch.as_tensor(out, dtype=dtype)
    if isinstance(R_est, torch.Tensor):
        return res.to(R_est.device)
    return res.numpy()


# ----------------------------------------------------------------------------- toolkit signatures

def _single(fn, *args, **kwargs) -> float:
    return float(np.asarray(fn(*args, **kwargs)).reshape(-1)[0])


def mssd(R_est, t_est, R_gt, t_gt, pts, syms: Sequence[Mapping[str, Any]]) -> float:
    """Maximum Symmetry-aware Surface Distance (BOP toolkit argument order and units)."""
    return _single(mssd_batch, np.asarray(R_est), np.asarray(t_est), np.asarray(R_gt), np.asarray(t_gt),
                   np.asarray(pts), syms)


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms: Sequence[Mapping[str, Any]]) -> float:
    """Maximum Symmetry-aware Projection Distance in pixels (BOP toolkit argument order)."""
    return _single(mspd_batch, np.asarray(R_est), np.asarray(t_est), np.asarray(R_gt), np.asarray(t_gt),
                   np.asarray(K), np.asarray(pts), syms)


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average Distance of model points (ADD, Hinterstoisser et al.), BOP toolkit argument order."""
    return _single(add_batch, np.asarray(R_est), np.asarray(t_est), np.asarray(R_gt), np.asarray(t_gt), np.asarray(pts))


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S / ADI: average distance to the closest model point, BOP toolkit argument order."""
    return _single(adi_batch, np.asarray(R_est), np.asarray(t_est), np.asarray(R_gt), np.asarray(t_gt), np.asarray(pts))
