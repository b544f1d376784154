# The paper's MV-YCB SymMovCam setting (Table 3): three views per scene, 15 epochs, TSDF at 2 mm.
# root: the SymMovCam folder (data/, image_sets/, dataset_config/); models_dir: YCB-Video's
# models/ (one folder per class with points.xyz). Validation reports the ADD(-S) family.
model:
  representation: tsdf
  voxel_size: 0.002
  num_classes: 21
data:
  source: mvycb
  root: datasets/mvycb_symmovcam
  models_dir: datasets/ycb_video/models
  train_split: train
  val_split: val
  frames: [50, 51, 52]
  val_scenes: 100
  num_workers: 4
train:
  epochs: 15
  roi_warmup_epochs: 1
  force_gt_epochs: 3
  batch_size: 1
  lr: 0.001
  warmup_steps: 500
  precision: bf16
  checkpoint_every: 1000
