# Seconds per step on a CPU: for tests and smoke runs, not for accuracy.
model:
  representation: pc
  voxel_size: 0.004
  num_classes: 3
  stem_channels: 8
  stem_blocks: 1
  roi_channels: [8, 16]
  roi_blocks: 1
  obj_channels: 16
  obj_blocks: 1
  cls_hidden: 16
  topk_min: 64
  topk_max: 4096
  pose_channels: 16
  pose_stages: 1
  attn_heads: 2
targets:
  model_points: 512
  rot_points: 32
  rot_max_voxels: 256
decode:
  icp_iterations: 10
data:
  source: synthetic
  parts: [hex_nut, angle_bracket, spur_gear]
  num_objects: [3, 5]
  cameras: 2
  image_size: [192, 160]
  train_scenes: 8
  val_scenes: 2
train:
  epochs: 2
  roi_warmup_epochs: 1
  steps_per_epoch: 3
  batch_size: 1
  lr: 0.002
  warmup_steps: 2
  precision: fp32
  deterministic: true  # exact resume on a multi-threaded CPU (train/loop.py)
  log_every: 1
