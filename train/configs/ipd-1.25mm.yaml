# The paper's IPD setting at 1.25 mm (Sec. 4.2): 20 epochs, 1 RoI warm-up epoch, the nine objects
# the paper trains and scores. As in the paper, the T-bracket (18, a 1.8 mm thin plate) is left
# out of training (its voxels are background to the network) and of the means (reported only).
# To train on it too: add 18 to data.obj_ids and set model.num_classes to 10.
# Put the BOP files under data.root (e.g. datasets/ipd with models/, train_pbr/, val/).
model:
  representation: tsdf
  voxel_size: 0.00125
  num_classes: 9
data:
  source: bop
  root: datasets/ipd
  train_split: train_pbr
  val_split: val
  obj_ids: [0, 1, 4, 8, 10, 11, 14, 19, 20]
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
