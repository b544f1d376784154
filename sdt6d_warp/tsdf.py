"""Multi-view depth fusion into a block-hashed sparse TSDF, and plain back-projection (Sec. 3.2).

`SparseTSDF` keeps blocks of L^3 voxels in the project's Warp hash table
(sdt6d_warp.hashmap / kernels/hashmap.py) and fuses depth images into them:

  integrate(depth, K, T_w2c)         one view, Open3D VoxelBlockGrid semantics: activate the
                                     blocks this view touches, then update those blocks with it
  integrate_views(depths, Ks, Ts)    many views, the paper's semantics: activate the blocks of
                                     every view first, then update every active voxel with every
                                     view, all views in one launch whatever their sizes
  voxels() / to_points_sdf()         observed voxel centres with their TSDF (the paper's P_sdf)
  nearest_observations()             per observed voxel, the view's phi nearest the surface
  extract_point_cloud()              surface points at the zero crossings of that field, with normals

`backproject` and `fuse_point_cloud` give the paper's vanilla representation: the union of the
back-projected depth points in the world frame, optionally averaged per voxel.

Conventions, where Open3D, BOP and spconv differ:
- Fusion follows Open3D's VoxelBlockGrid: s = d - z (z-depth), phi = clamp(s / tau, -1, 1) with
  tau = trunc_voxels * voxel_size, observations with s < -tau skipped, running average with
  weight 1 per observation (optionally capped at `max_weight`).
- Voxel origin: voxel g of the world grid has its centre at (g + 0.5) * voxel_size and covers
  [g, g + 1) * voxel_size, the same grid as sparse-tensor coordinates floor(p / voxel_size).
  (Open3D puts voxel g's sample at g * voxel_size, half a voxel off.)
- Projection: a voxel centre goes to the nearest pixel, pixel centres at integer coordinates
  (OpenCV / BOP). (Open3D truncates the projected coordinate instead.)
- Depth: depth_m = depth / depth_scale for every dtype, as in Open3D: the default 1000 reads uint16
  millimetres; pass 1.0 for float metres. A BOP depth_scale s (millimetres per unit) is 1000 / s
  here. 0, NaN, inf and values outside [depth_min, depth_max] are invalid and ignored.
- Extrinsics are world->camera 4x4 (BOP's cam_R_w2c, cam_t_w2c in metres), OpenCV camera axes.
- Extraction keeps voxels with weight >= weight_threshold (Open3D uses >, with a default of 3,
  which drops surfaces seen by three views or fewer); the default 1 keeps single-view surfaces.
- Extraction departs from Open3D in the field it reads: beside the averaged TSDF each voxel keeps
  its nearest observation (the smallest positive phi any view gave, else the negative phi
  closest to zero; kernels/tsdf.py nearer_observation). Free space is evidence, a negative
  value only says "behind some surface": at grazing views and in an object's shadow (within tau
  behind its front) views see a voxel through the object, and their average can put the zero
  crossing a few voxels off the surface where they disagree (up to 2.2 voxels on a sphere of
  8 voxels' radius resting on a plane, trunc 8 voxels), which the nearest observation does not.
  The averaged TSDF and its weights, what voxels() and to_points_sdf() return, stay Open3D's.

Arrays: inputs may be numpy arrays, Warp arrays or torch tensors; results come back as the kind of
the depth images last integrated (numpy before any), or as `kind=` asks. The volume's state lives
on its `device`; torch and Warp inputs must live there too (zero-copy), numpy inputs are copied
there. With CUDA torch tensors the kernels run on torch's current stream. torch is never imported.

Cost: an integration call is a packing launch per input array, one activation launch, one host
read of the block count (which is also where a full table is detected), one gather and one
integration launch; all buffers are kept and reused across calls.
"""
from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import warp as wp

from . import _arrays
from .hashmap import COORD_MAX, COORD_MIN, HashTableFullError, VoxelHashTable
from .kernels import tsdf as _k

__all__ = ["SparseTSDF", "backproject", "fuse_point_cloud", "HashTableFullError"]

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


def _check_rigid(T: np.ndarray, name: str) -> np.ndarray:
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 world->camera transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has non-finite entries")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-4 or np.linalg.det(R) <= 0 or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(
            f"{name} must be a rigid transform (rotation with det +1, bottom row [0, 0, 0, 1]); "
            f"got |R^T R - I| = {err:.3g}, det R = {np.linalg.det(R):.4g}, bottom row {T[3].tolist()}"
        )
    return T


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
class _ViewBatch:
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


def _load_views(batch: _ViewBatch, depths: Any, Ks: Any, Ts: Any, depth_scale, depth_min, depth_max, masks,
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
        _check_rigid(T, n)
    _check_depth_params(float(depth_scale), float(depth_min), float(depth_max))
    batch.load(images, Km, Tm, float(depth_scale), float(depth_min), float(depth_max), mask_list, pixel_stride, names)


def _first_array(x: Any) -> Any:
    return x[0] if isinstance(x, (list, tuple)) and len(x) else x


def _stream_for(device: str, kind: str):
    """Warp's stream of `device`, or torch's current stream when results go to CUDA torch."""
    return _arrays.stream_scope(device, kind == "torch")


def _scan_total(counts: wp.array, offsets: wp.array) -> int:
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


# ---------------------------------------------------------------------------------------------
# the volume
# ---------------------------------------------------------------------------------------------
class SparseTSDF:
    """A block-hashed sparse TSDF volume on one device.

    voxel_size: metres (> 0). block_resolution: L, voxels per block edge. trunc_voxels: tau in
    voxels. max_blocks: capacity of the block table; tsdf, weight and nearest observation take
    12 * L^3 bytes per block
    (4 KiB at L = 8), allocated up front. activation: "surface" activates the blocks holding a
    back-projected depth point (the paper's indicator I(b)); "band" also those the ray crosses
    within +-tau of the depth (as Open3D). pixel_stride: only every n-th pixel of each row and
    column activates blocks (Open3D uses 4); integration always uses every pixel. max_weight:
    cap of the per-voxel observation weight (inf: a plain running average).
    """

    def __init__(self, voxel_size: float, block_resolution: int = 8, trunc_voxels: float = 8.0,
                 max_blocks: int = 1 << 15, device: Any = "cpu", activation: str = "surface",
                 pixel_stride: int = 1, max_weight: float = math.inf):
        voxel_size = float(voxel_size)
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size}")
        if int(block_resolution) != block_resolution or not 1 <= int(block_resolution) <= 32:
            raise ValueError(f"block_resolution must be an integer in 1..32, got {block_resolution}")
        if not (np.isfinite(trunc_voxels) and trunc_voxels > 0):
            raise ValueError(f"trunc_voxels must be positive, got {trunc_voxels}")
        if int(max_blocks) != max_blocks or int(max_blocks) <= 0:
            raise ValueError(f"max_blocks must be a positive integer, got {max_blocks}")
        if activation not in ("surface", "band"):
            raise ValueError(f"activation must be 'surface' or 'band', got {activation!r}")
        if int(pixel_stride) != pixel_stride or int(pixel_stride) < 1:
            raise ValueError(f"pixel_stride must be a positive integer, got {pixel_stride}")
        if not max_weight >= 1:
            raise ValueError(f"max_weight must be >= 1, got {max_weight}")
        L = int(block_resolution)
        if int(max_blocks) * L ** 3 >= 2**31:
            raise ValueError(f"max_blocks * block_resolution^3 = {int(max_blocks) * L ** 3} exceeds the int32 voxel index")
        _arrays.init_warp()
        self.device = _arrays.normalize_device(device)
        self.voxel_size = voxel_size
        self.block_resolution = L
        self.trunc_voxels = float(trunc_voxels)
        self.trunc = self.trunc_voxels * voxel_size
        self.block_size = L * voxel_size
        self.max_blocks = int(max_blocks)
        self.activation = activation
        self.pixel_stride = int(pixel_stride)
        self.max_weight = float(max_weight)

        dev = self.device
        self.table = VoxelHashTable(self.max_blocks, device=dev)
        n_vox = self.max_blocks * L ** 3
        self._tsdf = wp.zeros(n_vox, dtype=wp.float32, device=dev)
        self._weight = wp.zeros(n_vox, dtype=wp.float32, device=dev)
        self._nearest = wp.zeros(n_vox, dtype=wp.float32, device=dev)
        self._block_coords = wp.zeros(self.max_blocks, dtype=wp.vec3i, device=dev)
        self._block_stamp = wp.full(self.max_blocks, value=-1, dtype=wp.int32, device=dev)
        self._slot_stamp = wp.full(self.table.capacity, value=-1, dtype=wp.int32, device=dev)
        self._range_errors = wp.zeros(1, dtype=wp.int32, device=dev)
        self._status = wp.zeros(3, dtype=wp.int32, device=dev)
        self._views = _ViewBatch(dev)
        self._num_blocks = 0
        self._stamp = 0
        self._kind = "numpy"
        self._broken: str | None = None

    # -- state ------------------------------------------------------------------------------
    @property
    def num_blocks(self) -> int:
        """Active blocks (no device read: the count is kept from the last activation)."""
        return self._num_blocks

    def reset(self) -> None:
        """Forget every block and observation; buffers are kept (only the used part is cleared)."""
        used = min(int(self.table.counter.numpy()[0]), self.max_blocks)
        n = used * self.block_resolution ** 3
        with wp.ScopedDevice(self.device):
            self.table.reset()
            if n:
                self._tsdf[:n].zero_()
                self._weight[:n].zero_()
                self._nearest[:n].zero_()
                self._block_stamp[:used].fill_(-1)
            self._slot_stamp.fill_(-1)
            self._range_errors.zero_()
        self._num_blocks = 0
        self._stamp = 0
        self._broken = None

    def block_coords(self, kind: str | None = None) -> Any:
        """(B, 3) int32 block coordinates of the active blocks, in dense-index order."""
        return _arrays.from_warp(wp.clone(self._block_coords[: self._num_blocks]), kind or self._kind)

    # -- integration ----------------------------------------------------------------------------
    def integrate(self, depth: Any, K: Any, T_w2c: Any, depth_scale: float = 1000.0, depth_min: float = 0.0,
                  depth_max: float = 3.0, mask: Any = None) -> None:
        """Fuse one depth image (H, W) seen with intrinsics K (3, 3) from world->camera T_w2c (4, 4).

        Open3D's semantics: the blocks this view touches are activated, then only those blocks are
        updated with this view. mask (H, W), optional: pixels where it is false or 0 are ignored.
        """
        self._integrate(depth, K, T_w2c, depth_scale, depth_min, depth_max, mask, single=True)

    def integrate_views(self, depths: Any, Ks: Any, Ts: Any, depth_scale: float = 1000.0,
                        depth_min: float = 0.0, depth_max: float = 3.0, masks: Any = None) -> None:
        """Fuse V views at once: a list of (H_i, W_i) depth images (sizes may differ) or one
        (V, H, W) array, Ks (V, 3, 3) or one shared (3, 3), Ts (V, 4, 4) world->camera.

        The paper's semantics: the blocks of every view are activated first, then every active
        voxel (including those of earlier calls) is updated with every view, in one launch.
        """
        self._integrate(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, single=False)

    def _integrate(self, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, single: bool) -> None:
        if self._broken:
            raise RuntimeError(self._broken)
        first = _first_array(depths)
        kind = _arrays.array_kind(first)
        inputs = [first] + ([_first_array(masks)] if masks is not None else [])
        with _arrays.torch_stream(self.device, *inputs):
            _load_views(self._views, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks,
                        self.pixel_stride, single)
            self._stamp += 1
            self._activate(self._views)
            self._update(self._views, only_touched=single)
        self._kind = kind

    def _activation_inputs(self, views: _ViewBatch) -> list:
        return [views.depth, views.pixel_offsets, views.run_offsets, views.widths, views.heights,
                views.K_inv, views.R_c2w, views.centre, views.num_views, self.pixel_stride,
                self.block_size, self.trunc, 1 if self.activation == "band" else 0]

    def _activate(self, views: _ViewBatch) -> None:
        t = self.table
        if views.num_runs:
            wp.launch(_k.activate_blocks, dim=views.num_runs,
                      inputs=self._activation_inputs(views) + [self.max_blocks, self._stamp],
                      outputs=[t.table_keys, t.table_values, t.counter, self._slot_stamp, self._range_errors],
                      device=self.device)
        wp.launch(_k.read_status, dim=1, inputs=[t.counter, self._range_errors], outputs=[self._status],
                  device=self.device)
        used, failed, out_of_range = (int(v) for v in self._status.numpy())
        if out_of_range:
            self._broken = ("the volume holds a partial update after a failed integration; call reset() "
                            "before integrating again")
            raise ValueError(
                f"{out_of_range} depth samples fall outside the block grid's coordinate range "
                f"({COORD_MIN}..{COORD_MAX} blocks of {self.block_size:g} m per axis); check the extrinsics "
                f"(world->camera, metres) and depth_scale"
            )
        if failed:
            needed = self._blocks_needed(views)
            self._broken = ("the block table overflowed in an earlier call; call reset() (or build a SparseTSDF "
                            "with a larger max_blocks) before integrating again")
            raise HashTableFullError(
                f"SparseTSDF needs {needed} blocks but has max_blocks={self.max_blocks}; construct it with "
                f"max_blocks >= {needed} (each block costs {12 * self.block_resolution ** 3} bytes)"
            )
        self._num_blocks = used
        wp.launch(_k.gather_blocks, dim=t.capacity,
                  inputs=[t.table_keys, t.table_values, self._slot_stamp],
                  outputs=[self._block_coords, self._block_stamp], device=self.device)

    def _blocks_needed(self, views: _ViewBatch) -> int:
        """Distinct blocks the volume would hold after this call (error path only): redo the
        activation into scratch tables, doubling them until one is large enough."""
        keys = self.table.table_keys.numpy()
        resident = keys[keys != np.uint64(0xFFFFFFFFFFFFFFFF)]
        size = max(2 * self.max_blocks, 2 * resident.size, 16)
        while True:
            scratch = VoxelHashTable(size, device=self.device)
            scratch.insert_keys(wp.array(resident, dtype=wp.uint64, device=self.device))
            slot_stamp = wp.zeros(scratch.capacity, dtype=wp.int32, device=self.device)
            errors = wp.zeros(1, dtype=wp.int32, device=self.device)
            wp.launch(_k.activate_blocks, dim=views.num_runs,
                      inputs=self._activation_inputs(views) + [size, 1],
                      outputs=[scratch.table_keys, scratch.table_values, scratch.counter, slot_stamp, errors],
                      device=self.device)
            used, failed = (int(v) for v in scratch.counter.numpy())
            if not failed:
                return used
            size *= 4

    def _update(self, views: _ViewBatch, only_touched: bool) -> None:
        L = self.block_resolution
        n = self._num_blocks * L * L * ((L + _k.SEGMENT - 1) // _k.SEGMENT)
        if n == 0:
            return
        wp.launch(_k.integrate_voxels, dim=n,
                  inputs=[views.depth, views.pixel_offsets, views.widths, views.heights, views.K, views.R_w2c,
                          views.t_w2c, views.num_views, self._block_coords, self._block_stamp,
                          1 if only_touched else 0, self._stamp, self.block_resolution, self.voxel_size,
                          self.trunc, self.max_weight],
                  outputs=[self._tsdf, self._weight, self._nearest], device=self.device)

    # -- read-out ------------------------------------------------------------------------------
    def voxels(self, min_weight: float = 1.0, kind: str | None = None):
        """(centres (M, 3) world metres, tsdf (M,), weight (M,)) of the voxels of active blocks with
        weight >= min_weight (min_weight=0 lists every voxel of every active block)."""
        kind = kind or self._kind
        with _stream_for(self.device, kind):
            centres, tsdf, weight, _ = self._observed(min_weight)
        return _arrays.from_warp(centres, kind), _arrays.from_warp(tsdf, kind), _arrays.from_warp(weight, kind)

    def nearest_observations(self, min_weight: float = 1.0, kind: str | None = None):
        """(M,) per voxel of voxels(min_weight), in its order: the observation nearest the surface,
        free space first (the smallest positive phi of any view, else the negative phi closest to
        zero; 0 for unobserved voxels). extract_point_cloud() finds its zero crossings."""
        kind = kind or self._kind
        with _stream_for(self.device, kind):
            nearest = self._observed(min_weight)[3]
        return _arrays.from_warp(nearest, kind)

    def _observed(self, min_weight: float):
        """Warp arrays (centres, tsdf, weight, nearest) of the voxels with weight >= min_weight."""
        from .kernels import tsdf_extract as _x

        n = self._num_blocks * self.block_resolution ** 3
        counts = wp.empty(n, dtype=wp.int32, device=self.device)
        offsets = wp.empty(n, dtype=wp.int32, device=self.device)
        if n:
            wp.launch(_x.count_observed, dim=n, inputs=[self._weight, float(min_weight)], outputs=[counts])
        m = _scan_total(counts, offsets)
        out = (wp.empty(m, dtype=wp.vec3, device=self.device),) + tuple(
            wp.empty(m, dtype=wp.float32, device=self.device) for _ in range(3))
        if m:
            wp.launch(_x.fill_observed, dim=n,
                      inputs=[self._tsdf, self._weight, self._nearest, self._block_coords, float(min_weight),
                              offsets, self.block_resolution, self.voxel_size],
                      outputs=list(out))
        return out

    def to_points_sdf(self, min_weight: float = 1.0, kind: str | None = None):
        """(M, 4) [x, y, z, phi] of the observed voxels: the paper's sparse representation P_sdf."""
        from .kernels import tsdf_extract as _x

        kind = kind or self._kind
        with _stream_for(self.device, kind):
            centres, tsdf, _, _ = self._observed(min_weight)
            m = tsdf.shape[0]
            out = wp.empty((m, 4), dtype=wp.float32, device=self.device)
            if m:
                wp.launch(_x.join_points_sdf, dim=m, inputs=[centres, tsdf], outputs=[out])
        return _arrays.from_warp(out, kind)

    def extract_point_cloud(self, weight_threshold: float = 1.0, max_step: float = 2.5, kind: str | None = None,
                            field: str = "nearest"):
        """Surface points (N, 3) and unit normals (N, 3) at the zero crossings of a voxel field.

        field="nearest" (default) reads the voxels' nearest observations (nearest_observations(),
        see the module docstring: exact on clean multi-view depth, within half a voxel on the
        analytic tests); field="tsdf" reads Open3D's averaged TSDF (the zero set Open3D
        extracts, smoother under sensor noise but biased where views disagree about occlusion).

        A point lies on each edge between neighbouring voxels (also across block borders) whose
        nearest observations change sign, both with weight >= weight_threshold, where the two
        observed distances differ by at most max_step voxels (a larger jump is an occlusion edge,
        where one view's ray passes beside an object and the next voxel's into it; a surface seen
        at up to about 65 degrees from its normal stays below the default 2.5). Normals are the
        normalised gradient of that field and point to the free side.
        """
        if not (max_step > 0):
            raise ValueError(f"max_step must be a positive number of voxels, got {max_step}")
        fields = {"nearest": self._nearest, "tsdf": self._tsdf}
        if field not in fields:
            raise ValueError(f"field must be 'nearest' or 'tsdf', got {field!r}")
        from .kernels import tsdf_extract as _x

        kind = kind or self._kind
        n = self._num_blocks * self.block_resolution ** 3
        t = self.table
        common = [fields[field], self._weight, t.table_keys, t.table_values, self._block_coords,
                  self.block_resolution]
        step = float(max_step) * self.voxel_size / self.trunc  # voxels -> phi
        with _stream_for(self.device, kind):
            counts = wp.empty(n, dtype=wp.int32, device=self.device)
            offsets = wp.empty(n, dtype=wp.int32, device=self.device)
            if n:
                wp.launch(_x.count_crossings, dim=n, inputs=common + [float(weight_threshold), step],
                          outputs=[counts])
            m = _scan_total(counts, offsets)
            points = wp.empty(m, dtype=wp.vec3, device=self.device)
            normals = wp.empty(m, dtype=wp.vec3, device=self.device)
            if m:
                wp.launch(_x.fill_crossings, dim=n,
                          inputs=common + [self.voxel_size, float(weight_threshold), step, offsets],
                          outputs=[points, normals])
        return _arrays.from_warp(points, kind), _arrays.from_warp(normals, kind)



# ---------------------------------------------------------------------------------------------
# the vanilla representation: back-projected points
# ---------------------------------------------------------------------------------------------
def backproject(depth: Any, K: Any, T_w2c: Any, depth_scale: float = 1000.0, depth_min: float = 0.0,
                depth_max: float = 3.0, mask: Any = None, voxel_size: float | None = None, device: Any = None):
    """World points (N, 3) of the valid pixels of one depth image, in pixel order (row-major),
    optionally averaged per voxel of `voxel_size` metres. Same conventions as SparseTSDF."""
    return _points(depth, K, T_w2c, depth_scale, depth_min, depth_max, mask, voxel_size, device, single=True)


def fuse_point_cloud(depths: Any, Ks: Any, Ts: Any, depth_scale: float = 1000.0, depth_min: float = 0.0,
                     depth_max: float = 3.0, masks: Any = None, voxel_size: float | None = None,
                     device: Any = None):
    """The paper's fused point cloud P: the union over views of the back-projected points
    (view by view, pixel order), or with `voxel_size` the mean point of each occupied voxel of
    that size (order unspecified on CUDA). depths / Ks / Ts as SparseTSDF.integrate_views."""
    return _points(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, voxel_size, device, single=False)


def _points(depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, voxel_size, device, single: bool):
    from .kernels import tsdf_points as _p

    first = _first_array(depths)
    kind = _arrays.array_kind(first)
    if device is None:
        device = _arrays.device_of(first)
    device = _arrays.normalize_device(device)
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive number of metres or None, got {voxel_size}")
    views = _ViewBatch(device)
    inputs = [first] + ([_first_array(masks)] if masks is not None else [])
    with _arrays.torch_stream(device, *inputs):
        _load_views(views, depths, Ks, Ts, depth_scale, depth_min, depth_max, masks, 1, single)
        n = views.num_pixels
        counts = wp.empty(n, dtype=wp.int32, device=device)
        offsets = wp.empty(n, dtype=wp.int32, device=device)
        wp.launch(_p.count_valid, dim=n, inputs=[views.depth], outputs=[counts])
        m = _scan_total(counts, offsets)
        points = wp.empty(m, dtype=wp.vec3, device=device)
        if m:
            wp.launch(_p.fill_points, dim=n,
                      inputs=[views.depth, views.pixel_offsets, views.widths, views.K_inv, views.R_c2w,
                              views.centre, views.num_views, offsets],
                      outputs=[points])
        if voxel_size is not None and m:
            points = _voxel_mean(points, float(voxel_size), device)
    return _arrays.from_warp(points, kind)


def _voxel_mean(points: wp.array, voxel_size: float, device: str) -> wp.array:
    from .kernels import tsdf_points as _p

    m = points.shape[0]
    keys = wp.empty(m, dtype=wp.uint64, device=device)
    errors = wp.zeros(1, dtype=wp.int32, device=device)
    wp.launch(_p.voxel_keys, dim=m, inputs=[points, voxel_size], outputs=[keys, errors])
    if int(errors.numpy()[0]):
        raise ValueError(f"{int(errors.numpy()[0])} points fall outside the voxel grid's coordinate range "
                         f"({COORD_MIN}..{COORD_MAX} voxels of {voxel_size:g} m per axis)")
    table = VoxelHashTable(m, device=device)
    table.insert_keys(keys)
    index = table.lookup_keys(keys)
    k = len(table)
    sums = wp.zeros(k, dtype=wp.vec3, device=device)
    counts = wp.zeros(k, dtype=wp.int32, device=device)
    wp.launch(_p.accumulate_voxels, dim=m, inputs=[points, index], outputs=[sums, counts])
    means = wp.empty(k, dtype=wp.vec3, device=device)
    wp.launch(_p.mean_voxels, dim=k, inputs=[sums, counts], outputs=[means])
    return means
