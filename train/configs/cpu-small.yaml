# Learning on two CPU cores in about 30 minutes: 4 mm point-cloud input, three part kinds, at
# most 8 parts per bin, 3 views. An experiment (benchmarks/RESULTS.md), not a CI test.
model:
  representation: pc
  voxel_size: 0.004
  num_classes: 3
  stem_channels: 16
  stem_blocks: 1
  roi_channels: [16, 32]
  roi_blocks: 1
  obj_channels: 32
  obj_blocks: 1
  cls_hidden: 32
  topk_min: 128
  topk_max: 8192
  pose_channels: 32
  pose_stages: 1
  attn_heads: 4
  offset_unit: 0.01
targets:
  rot_loss: symmetric  # measured: held-out AP 0.754-0.760 vs 0.753 with Chamfer (benchmarks/RESULTS.md)
  model_points: 1024
  rot_points: 64
  rot_max_voxels: 512
decode:
  icp_iterations: 20
data:
  source: synthetic
  parts: [hex_nut, angle_bracket, spur_gear]
  num_objects: [3, 8]
  cameras: 3
  image_size: [320, 256]
  train_seed: 0
  train_scenes: 4000
  val_seed: 1000
  val_scenes: 20
  tilt_deg: 5.0
train:
  epochs: 16
  roi_warmup_epochs: 1
  force_gt_epochs: 2
  steps_per_epoch: 150
  batch_size: 1
  lr: 0.002
  warmup_steps: 50
  precision: fp32
  validate_every: 1
  checkpoint_every: 50
