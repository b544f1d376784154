"""Depth images and cameras of one fusion call, checked and packed into device buffers.

SparseTSDF and the back-projection functions take views in the user's terms (a list of (H, W)
depth images of any size or one (V, H, W) stack, intrinsics, world->camera extrinsics, masks,
depth_scale); load_views() checks them and packs them into a ViewBatch: metric depth of every
view in one flat float32 buffer (view c owns pixels pixel_offsets[c] .. pixel_offsets[c + 1]),
cameras in two small buffers uploaded with one copy each, so that one kernel launch covers all
views. Buffers are kept and reused across calls. No torch import.
"""
from __future__ import annotations

import sys
import warnings
from typing import Any

import numpy as np
import warp as wp

from .. import _arrays
from ..kernels import tsdf as _k
from ..rigid import check_rigid

_DEPTH_DTYPES = {np.dtype(np.uint16): wp.uint16, np.dtype(np.int32): wp.int32,
                 np.dtype(np.float32): wp.float32, np.dtype(np.float64): wp.float64}
_FLOATS_PER_VIEW = 42  # K, K^-1, R_w2c, R_c2w (9 each), t_w2c, camera centre (3 each)


# ---------------------------------------------------------------------------------------------
# argument checks
# ---------------------------------------------------------------------------------------------
def _check_intrinsics(K: np.ndarray, name: str) -> np.ndarray:
    if K.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 intrinsic matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{name} has non-finite entries: {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9)):
        raise ValueError(
            f"{name} must be a pinhole intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
            f"fx, fy > 0, got {K.tolist()}"
        )
    return K


def _matrices(x: Any, count: int | None, size: int, name: str, allow_shared: bool) -> np.ndarray:
    """(count, size, size) float64 on the host from one matrix, a stack, or a list of them."""
    if isinstance(x, (list, tuple)):
        mats = [np.asarray(_arrays.to_numpy(m), dtype=np.float64) for m in x]
        arr = np.stack(mats) if mats else np.zeros((0, size, size))
    else:
        arr = np.asarray(_arrays.to_numpy(x), dtype=np.float64)
    if arr.ndim == 2 and allow_shared and count is not None:
        arr = np.broadcast_to(arr, (count,) + arr.shape)
    if arr.ndim != 3 or (count is not None and arr.shape[0] != count):
        want = f"({count}, {size}, {size})" if count is not None else f"(N, {size}, {size})"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


class DepthUnitsWarning(UserWarning):
    """Float depth that looks like metres was read with depth_scale=1000 (as millimetres)."""


# Valid float depth all below this many units, read as millimetres (depth_scale 1000), would put
# the whole scene within 2 cm of the camera: it is almost surely metres.
_METRES_HINT = 20.0


def _is_float_image(im: Any) -> bool:
    if _arrays.is_torch(im):
        return im.is_floating_point()
    if _arrays.is_warp(im):
        return im.dtype in (wp.float16, wp.float32, wp.float64)
    return np.asarray(im).dtype.kind == "f"


def _valid_max(im: Any) -> float:
    """Largest finite positive value of a float image (0 when it has none); one host read."""
    if _arrays.is_torch(im):
        t = im.detach()
        valid = t[(t > 0) & t.isfinite()]
        return float(valid.max()) if valid.numel() else 0.0
    a = _arrays.to_numpy(im)
    valid = a[(a > 0) & np.isfinite(a)]
    return float(valid.max()) if valid.size else 0.0


def resolve_depth_scale(depth_scale: float | None, images: list, name: str) -> float:
    """The depth_scale to divide by: None means metres (float depth only); with Open3D's 1000,
    float depth whose valid values all lie below 20 draws a DepthUnitsWarning (once per
    process, Python's default filter), since it is almost surely metres."""
    if depth_scale is None:
        for i, im in enumerate(images):
            if not _is_float_image(im):
                raise ValueError(f"depth_scale=None means float depth in metres, but {name}"
                                 f"{'' if len(images) == 1 else f'[{i}]'} holds {getattr(im, 'dtype', type(im))}; "
                                 "give its scale in units per metre (e.g. 1000 for uint16 millimetres)")
        return 1.0
    if float(depth_scale) == 1000.0:
        for im in images:
            if _is_float_image(im) and 0.0 < _valid_max(im) < _METRES_HINT:
                warnings.warn(f"{name}: float depth with every valid value below {_METRES_HINT:g} was given with "
                              "depth_scale=1000, which reads it as millimetres and fuses the scene 1000x too near; "
                              "for depth in metres pass depth_scale=1.0 (or None)", DepthUnitsWarning)
                break
    return depth_scale


def _check_depth_params(depth_scale: float, depth_min: float, depth_max: float) -> None:
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number (depth units per metre), got {depth_scale}")
    if not (depth_min >= 0 and depth_max > depth_min and np.isfinite(depth_max)):
        raise ValueError(f"need 0 <= depth_min < depth_max < inf (metres), got depth_min={depth_min}, "
                         f"depth_max={depth_max}")


def _split_images(x: Any, name: str) -> list:
    """A list of 2D images from a sequence of them or one (V, H, W) stack (kept as one entry)."""
    if isinstance(x, (list, tuple)):
        for i, im in enumerate(x):
            nd = len(np.shape(im)) if not hasattr(im, "ndim") else im.ndim
            if nd != 2:
                raise ValueError(f"{name}[{i}] must be a 2D (H, W) image, got shape {tuple(np.shape(im))}")
        return list(x)
    if not hasattr(x, "ndim"):
        x = np.asarray(x)
    if x.ndim != 3:
        raise ValueError(f"{name} must be a list of (H, W) images or one (V, H, W) array, got shape {tuple(x.shape)}")
    return [x]


def _image_shapes(images: list) -> list:
    """(H, W) per view; a (V, H, W) entry stands for V views."""
    shapes = []
    for im in images:
        sh = tuple(int(s) for s in im.shape)
        shapes.extend([sh[1:]] * sh[0] if len(sh) == 3 else [sh])
    return shapes


# ---------------------------------------------------------------------------------------------
# packed views: depth in one flat buffer, camera parameters in two small ones
# ---------------------------------------------------------------------------------------------
class ViewBatch:
    """Reusable device buffers holding the depth images and cameras of one call."""

    def __init__(self, device: str):
        self.device = device
        self.capacity = 0
        self.depth = wp.zeros(1, dtype=wp.float32, device=device)
        self.num_views = 0
        self.num_pixels = 0
        self.num_runs = 0

    def _reserve_views(self, n: int) -> None:
        if n <= self.capacity:
            return
        cap = max(n, 2 * self.capacity, 4)
        dev = self.device
        self._floats = wp.zeros(cap * _FLOATS_PER_VIEW, dtype=wp.float32, device=dev)
        self._ints = wp.zeros(4 * cap + 2, dtype=wp.int32, device=dev)
        pinned = dev != "cpu"
        self._floats_host = wp.zeros(cap * _FLOATS_PER_VIEW, dtype=wp.float32, device="cpu", pinned=pinned)
        self._ints_host = wp.zeros(4 * cap + 2, dtype=wp.int32, device="cpu", pinned=pinned)

        def view(base, offset, dtype, count):
            # typed windows onto one buffer, so that one copy uploads every camera
            return wp.array(ptr=base.ptr + 4 * offset, dtype=dtype, shape=(count,), device=dev, copy=False)

        f, i = self._floats, self._ints
        self.K = view(f, 0, wp.mat33, cap)
        self.K_inv = view(f, 9 * cap, wp.mat33, cap)
        self.R_w2c = view(f, 18 * cap, wp.mat33, cap)
        self.R_c2w = view(f, 27 * cap, wp.mat33, cap)
        self.t_w2c = view(f, 36 * cap, wp.vec3, cap)
        self.centre = view(f, 39 * cap, wp.vec3, cap)
        self.pixel_offsets = view(i, 0, wp.int32, cap + 1)
        self.run_offsets = view(i, cap + 1, wp.int32, cap + 1)
        self.widths = view(i, 2 * cap + 2, wp.int32, cap)
        self.heights = view(i, 3 * cap + 2, wp.int32, cap)
        self.capacity = cap

    def load(self, images: list, Ks: np.ndarray, Ts: np.ndarray, depth_scale: float, depth_min: float,
             depth_max: float, masks: list | None, pixel_stride: int, names: tuple[str, str]) -> None:
        """Validate and pack. `images` as _split_images returns; Ks (V,3,3), Ts (V,4,4) float64."""
        depth_name, mask_name = names
        shapes = _image_shapes(images)
        V = len(shapes)
        if V == 0:
            raise ValueError(f"{depth_name}: at least one depth image is needed")
        for (h, w), idx in zip(shapes, range(V)):
            if h <= 0 or w <= 0:
                raise ValueError(f"{depth_name}[{idx}] is empty: shape ({h}, {w})")
        sizes = np.array([h * w for h, w in shapes], dtype=np.int64)
        pixel_offsets = np.concatenate([[0], np.cumsum(sizes)])
        run = int(_k.RUN)
        runs = np.array([((h + pixel_stride - 1) // pixel_stride) * (((w + pixel_stride - 1) // pixel_stride + run - 1) // run)
                         for h, w in shapes], dtype=np.int64)
        run_offsets = np.concatenate([[0], np.cumsum(runs)])
        if pixel_offsets[-1] >= 2**31:
            raise ValueError(f"{depth_name}: {pixel_offsets[-1]} pixels in all views exceed the int32 pixel index")
        self._reserve_views(V)
        cap = self.capacity

        # cameras -> one host buffer -> one copy
        fh = self._floats_host.numpy()
        ih = self._ints_host.numpy()
        R = Ts[:, :3, :3]
        t = Ts[:, :3, 3]
        R_c2w = np.transpose(R, (0, 2, 1))
        fh[0:9 * V] = Ks.reshape(-1)
        fh[9 * cap:9 * cap + 9 * V] = np.linalg.inv(Ks).reshape(-1)
        fh[18 * cap:18 * cap + 9 * V] = R.reshape(-1)
        fh[27 * cap:27 * cap + 9 * V] = R_c2w.reshape(-1)
        fh[36 * cap:36 * cap + 3 * V] = t.reshape(-1)
        fh[39 * cap:39 * cap + 3 * V] = (-np.einsum("vij,vj->vi", R_c2w, t)).reshape(-1)
        ih[0:V + 1] = pixel_offsets
        ih[cap + 1:cap + 2 + V] = run_offsets
        ih[2 * cap + 2:2 * cap + 2 + V] = [w for _, w in shapes]
        ih[3 * cap + 2:3 * cap + 2 + V] = [h for h, _ in shapes]
        wp.copy(self._floats, self._floats_host)
        wp.copy(self._ints, self._ints_host)

        total = int(pixel_offsets[-1])
        if self.depth.shape[0] < total:
            self.depth = wp.empty(max(total, int(1.25 * self.depth.shape[0])), dtype=wp.float32, device=self.device)
        self.num_views = V
        self.num_pixels = total
        self.num_runs = int(run_offsets[-1])
        self.shapes = shapes

        if masks is not None:
            mask_shapes = _image_shapes(masks)
            if mask_shapes != shapes:
                raise ValueError(f"{mask_name} must match the depth images' shapes {shapes}, got {mask_shapes}")
            if len(masks) != len(images):
                masks = [m for m in masks]
        view = 0
        for j, im in enumerate(images):
            nviews = im.shape[0] if im.ndim == 3 else 1
            name = depth_name if len(images) == 1 and im.ndim == 3 else f"{depth_name}[{j}]"
            src = self._as_depth(im, name)
            offset = int(pixel_offsets[view])
            scalars = [float(depth_scale), float(depth_min), float(depth_max), offset]
            if masks is None:
                wp.launch(_k.pack_depth, dim=src.shape[0], inputs=[src] + scalars, outputs=[self.depth],
                          device=self.device)
            else:
                mask_arr = self._as_mask(masks, j, view, nviews, mask_name)
                wp.launch(_k.pack_depth_masked, dim=src.shape[0], inputs=[src, mask_arr] + scalars,
                          outputs=[self.depth], device=self.device)
            view += nviews

    def _as_depth(self, im: Any, name: str) -> wp.array:
        kind = _arrays.array_kind(im)
        if kind != "numpy" and _arrays.device_of(im) != self.device:
            raise ValueError(f"{name} lives on {_arrays.device_of(im)} but the volume is on {self.device}")
        if kind == "torch":
            t = im.detach()
            dtype = _torch_depth_dtype(t)
            if dtype is None:
                t = t.float()
                dtype = wp.float32
            return wp.from_torch(t.contiguous().reshape(-1), dtype=dtype)
        if kind == "warp":
            dtype = im.dtype if im.dtype in (wp.uint16, wp.int32, wp.float32, wp.float64) else None
            if dtype is None or not im.is_contiguous:
                a = im.numpy()
                return self._as_depth(a, name)
            return im.flatten()
        a = np.asarray(im)
        if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise ValueError(f"{name} must hold numbers (uint16 millimetres, float metres, ...), got dtype {a.dtype}")
        if a.dtype not in _DEPTH_DTYPES:
            a = a.astype(np.float32)
        a = np.ascontiguousarray(a).reshape(-1)
        return wp.array(a, dtype=_DEPTH_DTYPES[a.dtype], device=self.device, copy=self.device != "cpu")

    def _as_mask(self, masks: list, j: int, view: int, nviews: int, name: str) -> wp.array:
        # masks may be given as one stack or a list, independently of how the depths came
        flat = []
        for m in masks:
            if (m.ndim if hasattr(m, "ndim") else np.ndim(m)) == 3:
                flat.extend(m[k] for k in range(m.shape[0]))
            else:
                flat.append(m)
        parts = flat[view:view + nviews]
        out = []
        for k, m in enumerate(parts):
            kind = _arrays.array_kind(m)
            if kind == "torch":
                if _arrays.device_of(m) != self.device:
                    raise ValueError(f"{name}[{view + k}] lives on {_arrays.device_of(m)}, the volume on {self.device}")
                out.append(wp.from_torch((m.detach() != 0).to(dtype=_torch_uint8()).contiguous().reshape(-1), dtype=wp.uint8))
            else:
                a = np.ascontiguousarray(_arrays.to_numpy(m) != 0).view(np.uint8).reshape(-1)
                out.append(wp.array(a, dtype=wp.uint8, device=self.device))
        if len(out) == 1:
            return out[0]
        joined = wp.empty(sum(o.shape[0] for o in out), dtype=wp.uint8, device=self.device)
        pos = 0
        for o in out:
            wp.copy(joined, o, dest_offset=pos, count=o.shape[0])
            pos += o.shape[0]
        return joined


def _torch_depth_dtype(t: Any):
    torch = sys.modules["torch"]
    return {torch.float32: wp.float32, torch.float64: wp.float64, torch.int32: wp.int32}.get(t.dtype)


def _torch_uint8():
    return sys.modules["torch"].uint8


def load_views(batch: ViewBatch, depths: Any, Ks: Any, Ts: Any, depth_scale, depth_min, depth_max, masks,
                pixel_stride: int, single: bool) -> None:
    names = ("depth", "mask") if single else ("depths", "masks")
    if single:
        if not hasattr(depths, "ndim"):
            depths = np.asarray(depths)
        if depths.ndim != 2:
            raise ValueError(f"depth must be a 2D (H, W) image, got shape {tuple(depths.shape)}")
        images = [depths]
        mask_list = None if masks is None else [masks]
        Km = _matrices(Ks, 1, 3, "K", allow_shared=True)
        Tm = _matrices(Ts, 1, 4, "T_w2c", allow_shared=True)
        knames, tnames = ["K"], ["T_w2c"]
    else:
        images = _split_images(depths, "depths")
        V = len(_image_shapes(images))
        mask_list = None if masks is None else _split_images(masks, "masks")
        Km = _matrices(Ks, V, 3, "Ks", allow_shared=True)
        Tm = _matrices(Ts, V, 4, "Ts", allow_shared=False)
        knames = [f"Ks[{i}]" for i in range(V)]
        tnames = [f"Ts[{i}]" for i in range(V)]
    for K, n in zip(Km, knames):
        _check_intrinsics(K, n)
    for T, n in zip(Tm, tnames):
        check_rigid(T, n)
    depth_scale = resolve_depth_scale(depth_scale, images, names[0])
    _check_depth_params(float(depth_scale), float(depth_min), float(depth_max))
    batch.load(images, Km, Tm, float(depth_scale), float(depth_min), float(depth_max), mask_list, pixel_stride, names)


def first_array(x: Any) -> Any:
    return x[0] if isinstance(x, (list, tuple)) and len(x) else x


def scan_total(counts: wp.array, offsets: wp.array) -> int:
    """Exclusive scan of counts into offsets; returns the total (one host read)."""
    n = counts.shape[0]
    if n == 0:
        return 0
    wp.utils.array_scan(counts, offsets, inclusive=False)
    last = wp.empty(2, dtype=wp.int32, device=counts.device)
    wp.copy(last, offsets, dest_offset=0, src_offset=n - 1, count=1)
    wp.copy(last, counts, dest_offset=1, src_offset=n - 1, count=1)
    a, b = (int(v) for v in last.numpy())
    return a + b
