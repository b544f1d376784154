"""SDT6DCriterion: ground truth + network output -> the named loss terms and stage statistics.

The training loop calls `assign` before the forward pass (the GT object voxels it returns are the
`force_keep` set of top-K) and the criterion after it. Terms follow losses.py; the statistics
(tensors, read by the loop when it logs) say how each stage treats the ground truth:
  roi_recall     fraction of GT object voxels whose coarse parent the RoI head kept
  roi_drop       fraction of background voxels the RoI head dropped
  topk_recall    fraction of GT object voxels of I that top-K kept on its own (forced ones aside)
  topk_over_max  voxels of the batch above topk_tau that the topk_max bound left out
  n_input, n_coarse, n_lifted, n_selected   voxel counts per stage (batch totals)
"""
from __future__ import annotations

import torch

from ..sparse.ops import voxel_centers
from ..sparse.tensor import SparseTensor
from .config import ModelConfig, TargetConfig
from .heads import adaptive_topk
from .losses import (chamfer_rotation_loss, gaussian_focal_loss, offset_loss, rotation_subset, sigmoid_focal_loss,
                     symmetric_rotation_loss, weighted_cross_entropy)
from .objects import ObjectSet
from .sdt6d import SDT6DOutput
from .targets import BatchGT, assign_voxels, class_targets, offset_targets, roi_heatmap

LOSS_TERMS = ("roi", "obj", "cls", "t", "rot")


class SDT6DCriterion:
    def __init__(self, model_config: ModelConfig, target_config: TargetConfig, objects: ObjectSet):
        if objects.num_classes != model_config.num_classes:
            raise ValueError(f"the object set has {objects.num_classes} classes, the model {model_config.num_classes}")
        self.model_config = model_config
        self.config = target_config
        self.objects = objects
        self.sigma_center, self.sigma_boundary = target_config.sigma_metres(model_config.voxel_size,
                                                                            model_config.coarse_voxel_size)
        self.object_distance = target_config.object_distance_for(model_config.voxel_size)

    def to(self, device) -> "SDT6DCriterion":
        self.objects = self.objects.to(device)
        return self

    def assign(self, x: SparseTensor, gt: BatchGT) -> torch.Tensor:
        """(N,) instance of every input voxel (-1 background)."""
        return assign_voxels(x, gt, self.objects, self.object_distance)

    def __call__(self, x: SparseTensor, out: SDT6DOutput, gt: BatchGT, instance: torch.Tensor,
                 generator: torch.Generator | None = None) -> tuple[dict, dict]:
        cfg = self.config
        heat = roi_heatmap(out.roi.coarse, gt, self.objects, self.sigma_center, self.sigma_boundary)
        terms = {"roi": gaussian_focal_loss(out.roi.logits, heat, cfg.roi_focal_alpha, cfg.roi_focal_gamma)}
        fg = instance >= 0
        stats = {"n_input": torch.tensor(len(x)), "n_coarse": torch.tensor(len(out.roi.coarse))}
        kept_parent = out.roi.keep[out.roi.fine_to_coarse]
        stats["roi_recall"] = (kept_parent & fg).sum() / fg.sum().clamp(min=1)
        stats["roi_drop"] = (~kept_parent & ~fg).sum() / (~fg).sum().clamp(min=1)
        if out.obj_logits is None:  # RoI-only forward (warm-up)
            return terms, stats

        inst_i = instance[out.lifted_index]
        terms["obj"] = sigmoid_focal_loss(out.obj_logits, (inst_i >= 0).float(), cfg.obj_focal_alpha, cfg.obj_focal_gamma)
        terms["cls"] = weighted_cross_entropy(out.cls_logits, class_targets(inst_i, gt), cfg.class_weighting)

        sel_inst = inst_i[out.selected]
        obj_rows = torch.nonzero(sel_inst >= 0).squeeze(1)
        centres = voxel_centers(x)[out.selected_index[obj_rows]]
        t_target = offset_targets(centres, sel_inst[obj_rows], gt, self.objects)
        terms["t"] = offset_loss(out.offsets[obj_rows], t_target, self.model_config.offset_unit, cfg.offset_beta)

        rows = obj_rows[rotation_subset(len(obj_rows), cfg.rot_max_voxels, generator, obj_rows.device)]
        inst = sel_inst[rows]
        R_true = gt.poses[inst, :3, :3].to(out.rotations.device)
        points = self.objects.rot_points.to(out.rotations.device)[gt.classes[inst]]
        if cfg.rot_loss == "symmetric":
            syms = self.objects.symmetries.to(out.rotations.device)[gt.classes[inst]]
            terms["rot"] = symmetric_rotation_loss(out.rotations[rows], R_true, points, syms,
                                                   self.model_config.offset_unit)
        else:
            terms["rot"] = chamfer_rotation_loss(out.rotations[rows], R_true, points, self.model_config.offset_unit)

        # top-K recall of the GT object voxels of I, without the forced ones: what inference would keep
        c = self.model_config
        own = adaptive_topk(torch.sigmoid(out.obj_logits.detach().float()),
                            x.indices[out.lifted_index, 0], x.batch_size, c.topk_tau, c.topk_min, c.topk_max)
        own_mask = torch.zeros(len(inst_i), dtype=torch.bool, device=inst_i.device)
        own_mask[own] = True
        fg_i = inst_i >= 0
        stats["topk_recall"] = (own_mask & fg_i).sum() / fg_i.sum().clamp(min=1)
        # voxels above topk_tau that the topk_max bound left out (0 unless a scene passes it)
        scene_of = x.indices[out.lifted_index, 0].long()
        above = torch.bincount(scene_of, weights=(torch.sigmoid(out.obj_logits.detach().float()) > c.topk_tau).float(),
                               minlength=x.batch_size)
        stats["topk_over_max"] = (above - c.topk_max).clamp(min=0).sum()
        stats["n_lifted"] = torch.tensor(len(out.lifted_index))
        stats["n_selected"] = torch.tensor(len(out.selected))
        return terms, stats
