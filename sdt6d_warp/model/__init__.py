"""The SDT-6D network (paper Sec. 3.3-3.6): staged heatmaps, dual-window sparse transformer, voting pose head.

Modules, in the order a scene flows through them:
  config.py     ModelConfig, TargetConfig, DecodeConfig: every hyperparameter, validated, from/to YAML
  inputs.py     SceneFuser (depth views -> sparse TSDF or point cloud), batch_scenes (-> SparseTensor)
  objects.py    ObjectSet: the known models as points, centres and diameters, in metres
  blocks.py     residual submanifold blocks (norm, activation)
  roi.py        the coarse RoI U-Net, Eq. 5 soft assignment, lifting to the set I
  heads.py      objectness and the objectness-conditioned class head, adaptive top-K (the set I')
  attention.py  dual-window sparse transformer block (window self-attention, SphereFormer style)
  pose.py       the pose head: centre offsets and 6D rotations
  sdt6d.py      SDT6D: the stages composed; forward returns named outputs (SDT6DOutput)
  targets.py    ground truth -> per-voxel targets (nearest-surface assignment, Eq. 3 heatmap, offsets)
  losses.py     Gaussian focal, focal, weighted CE, smooth L1, Chamfer
  criterion.py  SDT6DCriterion: targets + outputs -> the named loss terms and stage statistics
  decode.py     votes -> DBSCAN -> aggregated poses -> batched ICP (Detections)
Names are imported lazily, so importing the package builds nothing (decode() lives in .decode,
whose module name it shares).
"""
import importlib

_EXPORTS = {
    "ModelConfig": ".config", "TargetConfig": ".config", "DecodeConfig": ".config",
    "SceneFuser": ".inputs", "FusedScene": ".inputs", "batch_scenes": ".inputs",
    "ObjectSet": ".objects", "SDT6D": ".sdt6d", "SDT6DOutput": ".sdt6d",
    "BatchGT": ".targets", "SDT6DCriterion": ".criterion", "Detections": ".decode",
    "DualWindowBlock": ".attention",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sdt6d_warp.model' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
