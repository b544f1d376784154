model:
  representation: pc
  voxel_size: 0.004
  tsdf_max_abs_phi: 1.0
  tsdf_features: phi
  num_classes: 8
  stem_channels: 16
  stem_blocks: 1
  coarse_factor: 10
  roi_channels:
  - 16
  - 32
  roi_blocks: 1
  roi_beta: 10.0
  roi_eps: 0.02
  roi_kappa: 0.5
  obj_channels: 32
  obj_blocks: 1
  cls_hidden: 32
  topk_tau: 0.3
  topk_min: 128
  topk_max: 8192
  pose_channels: 32
  pose_stages: 1
  attn_heads: 4
  small_window: 0.016
  medium_window: 0.064
  window_branches:
  - small
  - medium
  ffn_ratio: 2.0
  offset_unit: 0.01
  norm: batch
targets:
  object_distance: null
  model_points: 1024
  roi_sigma_center: 6.0
  roi_sigma_boundary: 4.0
  roi_sigma_unit: fine
  roi_focal_alpha: 4.0
  roi_focal_gamma: 2.0
  obj_focal_alpha: 0.25
  obj_focal_gamma: 2.0
  class_weighting: inverse_log
  offset_beta: 0.002
  rot_points: 64
  rot_max_voxels: 512
  rot_loss: symmetric
  loss_weights:
    roi: 1.0
    obj: 3.0
    cls: 2.0
    t: 3.0
    rot: 1.0
decode:
  vote_tau: 0.5
  dbscan_eps_rel: 0.1
  dbscan_min_samples: 5
  top_fraction: 0.5
  top_min: 3
  score_size_scale: 20.0
  max_per_scene: 100
  icp_iterations: 20
  icp_radius_rel: 0.75
  icp_distance_rel: 0.1
data:
  source: synthetic
  parts: null
  num_objects:
  - 15
  - 25
  cameras: 3
  image_size:
  - 320
  - 256
  train_seed: 0
  train_scenes: 20000
  val_seed: 1000
  val_scenes: 16
  root: null
  train_split: train_pbr
  val_split: val
  sensors: null
  obj_ids: null
  exclude_obj_ids: []
  models_dir: null
  frames:
  - 50
  - 51
  - 52
  rotate_z: true
  tilt_deg: 5.0
  view_dropout: 0.0
  min_views: 2
  depth_noise: 0.0
  num_workers: 0
  cache_dir: null
train:
  epochs: 90
  roi_warmup_epochs: 1
  force_gt_epochs: 2
  batch_size: 1
  steps_per_epoch: 300
  lr: 0.002
  min_lr_ratio: 0.05
  weight_decay: 0.0001
  betas:
  - 0.9
  - 0.999
  warmup_steps: 100
  grad_clip: 10.0
  precision: fp32
  seed: 0
  deterministic: false
  checkpoint_every: 100
  validate_every: 2
  log_every: 50
  best_metric: AP
  cpu_threads: 1
