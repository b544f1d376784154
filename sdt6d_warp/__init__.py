"""sdt6d-warp: a sparse 3D toolkit for multi-view 6D pose estimation in bin picking (SDT-6D).

Modules, each importable on its own and without a GPU:
  tsdf      multi-view depth fusion into a block-hashed sparse TSDF (numpy + Warp, no torch)
  hashmap   the voxel hash table every sparse structure stands on
  sparse    SparseTensor, kernel maps and sparse convolution as torch autograd functions
  nearest   the grouped nearest-neighbour index behind nearest_surface and the ICP
  cluster   DBSCAN on votes;  icp  batched ICP refinement
  data      BOP-format loading and the synthetic multi-view bin-scene generator
  metrics   BOP pose-detection metrics and the ADD(-S) family
  fuse      one multi-view sample fused to points, and the PLY / NPZ point files
  demo      the whole job on held-out synthetic bins (sdt6d demo)
  commands  the `sdt6d` command line: one module per command, one error convention
The Warp kernels behind them live in sdt6d_warp.kernels (kernels/ in the repository).
"""
__version__ = "0.1.0"
