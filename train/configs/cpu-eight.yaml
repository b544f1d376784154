# All eight procedural parts in bins of the accuracy suite's typical clutter (15 to 25 parts),
# learned on one CPU core in about an hour: 4 mm point-cloud input, 3 views of 320x256, the
# cpu-small widths (0.37 M parameters). Chosen by 900-step pilots (benchmarks/RESULTS.md): wider
# layers learned no faster per step and ran 17 % slower, more rotation supervision did not help.
# Reached typical-level AP 0.317 in 4,200 steps (58 min), short of a demo model. Training seed 0 and
# validation seed 1000 are disjoint from the accuracy suite's bins (seeds 7101, 7201, 7301).
model:
  representation: pc
  voxel_size: 0.004
  num_classes: 8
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
  rot_loss: symmetric
  model_points: 1024
  rot_points: 64
  rot_max_voxels: 512
decode:
  icp_iterations: 20
data:
  source: synthetic
  parts: null
  num_objects: [15, 25]
  cameras: 3
  image_size: [320, 256]
  train_seed: 0
  train_scenes: 20000
  val_seed: 1000
  val_scenes: 16
  tilt_deg: 5.0
train:
  epochs: 14
  roi_warmup_epochs: 1
  force_gt_epochs: 2
  steps_per_epoch: 300
  batch_size: 1
  lr: 0.002
  warmup_steps: 100
  precision: fp32
  validate_every: 2
  checkpoint_every: 100
  log_every: 50
