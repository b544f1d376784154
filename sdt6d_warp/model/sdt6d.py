"""SDT6D: the whole network, one nn.Module composing the stages (paper Fig. 2, Sec. 3.3-3.6).

    x (SparseTensor, N fine voxels, 4 channels)
      -> stem (SubM residual blocks at theta)                          fine features
      -> RoIHead (coarse U-Net, Eq. 5 soft assignment)                 kept coarse voxels, a
      -> lift (kept fine voxels + a x parent features)                 the set I (M voxels)
      -> ObjectnessHead (objectness, conditioned classes)              p_obj, class logits on I
      -> adaptive_topk (+ forced GT voxels in training)                the set I' (K voxels)
      -> PoseHead (SubM + dual-window transformer, two branches)       offsets, rotations on I'

`forward` returns an `SDT6DOutput` of named tensors with the index chains that relate the sets
(I' -> I -> input voxels), so targets, losses and decoding can address any stage. With
stages="roi" it stops after the RoI head (the warm-up epoch trains that head alone).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.profiler import record_function

from ..sparse.modules import SubMConv3d
from ..sparse.tensor import SparseTensor
from .blocks import ConvNormAct, residual_stack, run_stack, subset
from .config import ModelConfig
from .heads import ObjectnessHead, adaptive_topk
from .pose import PoseHead
from .roi import RoIHead, RoIOutput, lift

STAGES = ("roi", "all")


@dataclass
class SDT6DOutput:
    roi: RoIOutput
    lifted_index: torch.Tensor | None = None  # (M,) the set I as indices into the input voxels
    obj_logits: torch.Tensor | None = None  # (M,)
    cls_logits: torch.Tensor | None = None  # (M, num_classes + 1)
    selected: torch.Tensor | None = None  # (K,) the set I' as indices into I
    offsets: torch.Tensor | None = None  # (K, 3) metres
    rot6d: torch.Tensor | None = None  # (K, 6)
    rotations: torch.Tensor | None = None  # (K, 3, 3)

    @property
    def selected_index(self) -> torch.Tensor:
        """(K,) the set I' as indices into the input voxels."""
        return self.lifted_index[self.selected]

    @property
    def obj_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.obj_logits.float())

    @property
    def cls_prob(self) -> torch.Tensor:
        return torch.softmax(self.cls_logits.float(), dim=1)


class SDT6D(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c0 = config.stem_channels
        self.stem_in = ConvNormAct(SubMConv3d(config.in_channels, c0, 3, bias=False, indice_key="fine"), c0,
                                   config.norm)
        self.stem = residual_stack(c0, c0, config.stem_blocks, "fine", config.norm)
        self.roi = RoIHead(config)
        self.objectness = ObjectnessHead(config, c0 + self.roi.out_channels)
        self.pose = PoseHead(config, 2 * config.obj_channels)

    def forward(self, x: SparseTensor, force_keep: torch.Tensor | None = None, stages: str = "all") -> SDT6DOutput:
        """x: the batched input (inputs.batch_scenes). force_keep: optional (N,) bool over the input
        voxels that top-K must keep if they reach I (training: the GT object voxels)."""
        if stages not in STAGES:
            raise ValueError(f"stages must be one of {STAGES}, got {stages!r}")
        if x.features.shape[1] != self.config.in_channels:
            raise ValueError(f"x has {x.features.shape[1]} feature channels, the model expects {self.config.in_channels}")
        if x.voxel_size is None or abs(x.voxel_size - self.config.voxel_size) > 1e-9:
            raise ValueError(f"x has voxel_size {x.voxel_size}, the model was configured for {self.config.voxel_size}")
        if force_keep is not None and force_keep.shape != (len(x),):
            raise ValueError(f"force_keep must have shape ({len(x)},), got {tuple(force_keep.shape)}")
        # each stage is a named profiler range (free when no profiler runs): benchmarks/measure_stages.py
        with record_function("sdt6d.stem"):
            fine = run_stack(self.stem, self.stem_in(x))
        with record_function("sdt6d.roi"):
            roi = self.roi(fine)
        if stages == "roi":
            return SDT6DOutput(roi)
        with record_function("sdt6d.lift"):
            lifted, lifted_index = lift(fine, roi)
        with record_function("sdt6d.objectness"):
            obj = self.objectness(lifted)
        c = self.config
        with record_function("sdt6d.topk"):
            keep = None if force_keep is None else force_keep.to(lifted_index.device)[lifted_index]
            selected = adaptive_topk(torch.sigmoid(obj.obj_logits.detach().float()), lifted.indices[:, 0],
                                     x.batch_size, c.topk_tau, c.topk_min, c.topk_max, keep)
        with record_function("sdt6d.pose"):
            pose_in = torch.cat([obj.trunk.features[selected], obj.obj_features[selected]], dim=1)
            pose = self.pose(subset(lifted, selected, pose_in))
        return SDT6DOutput(roi, lifted_index, obj.obj_logits, obj.cls_logits, selected, pose.offsets, pose.rot6d,
                           pose.rotations)
