# The default GPU run: generated bins of all eight procedural parts at 2 mm, sparse TSDF input,
# four cameras (one overhead, three on a ring), the paper's network widths of this project.
model:
  representation: tsdf
  voxel_size: 0.002
  num_classes: 8
targets:
  rot_loss: symmetric  # measured: held-out AP 0.754-0.760 vs 0.753 with Chamfer (benchmarks/RESULTS.md)
  rot_points: 256
  rot_max_voxels: 4096
data:
  source: synthetic
  num_objects: [10, 25]
  cameras: 4
  image_size: [640, 512]
  train_seed: 0
  train_scenes: 100000
  val_seed: 1000
  val_scenes: 20
train:
  epochs: 8
  roi_warmup_epochs: 1
  force_gt_epochs: 2
  steps_per_epoch: 400
  batch_size: 2
  lr: 0.001
  warmup_steps: 200
  precision: bf16
  checkpoint_every: 200
  validate_every: 2
