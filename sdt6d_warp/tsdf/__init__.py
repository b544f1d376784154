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
  millimetres; pass 1.0 (or None, which means metres and accepts float depth only) for float
  metres, as every MultiViewSample holds. Float depth whose valid values all lie below 20 given
  with depth_scale 1000 is almost surely metres and draws a DepthUnitsWarning. A BOP depth_scale
  s (millimetres per unit) is 1000 / s here. 0, NaN, inf and values outside [depth_min,
  depth_max] are invalid and ignored.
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

The package, one concern per file:
  views.py        argument checks and the packing of depth images and cameras into device buffers
  volume.py       SparseTSDF: block storage, growth, integration, read-out, extraction
  backproject.py  backproject / fuse_point_cloud, the back-projected point representation
"""
from ..hashmap import HashTableFullError
from .backproject import backproject, fuse_point_cloud
from .views import DepthUnitsWarning
from .volume import SparseTSDF

__all__ = ["SparseTSDF", "backproject", "fuse_point_cloud", "HashTableFullError", "DepthUnitsWarning"]
