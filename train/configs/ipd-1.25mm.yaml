# The paper's IPD setting at 1.25 mm (Sec. 4.2): 20 epochs, 1 RoI warm-up epoch, the nine scored
# objects plus the T-bracket (18), which is trained on but left out of the means as the paper
# does. Put the BOP files under data.root (e.g. datasets/ipd with models/, train_pbr/, val/).
model:
  representation: tsdf
  voxel_size: 0.00125
  num_classes: 10
data:
  source: bop
  root: datasets/ipd
  train_split: train_pbr
  val_split: val
  obj_ids: [0, 1, 4, 8, 10, 11, 14, 18, 19, 20]
  exclude_obj_ids: [18]
  view_dropout: 0.25
  min_views: 2
  num_workers: 4
  val_scenes: 50
train:
  epochs: 20
  roi_warmup_epochs: 1
  force_gt_epochs: 3
  batch_size: 1
  lr: 0.001
  warmup_steps: 500
  precision: bf16
  checkpoint_every: 1000
