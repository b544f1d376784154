"""The RoI heatmap head (paper Sec. 3.3): a sparse U-Net on the coarse grid, soft assignment, lifting.

The stem's fine features are averaged onto the coarse grid (voxel size coarse_factor x theta,
`sparse.coarsen`). A U-Net of residual SubM blocks runs there: level l has roi_channels[l]
channels, a strided SparseConv3d (k 3, stride 2) goes down a level, a SparseInverseConv3d with the
same indice_key comes back up onto exactly the sites it left, and the skip features of that level
are concatenated and fused by a linear layer. A linear head gives the RoI logit h per coarse voxel;
H_hat = sigmoid(h) is the heatmap of Eq. 3/4.

Soft assignment (Eq. 5): a = sigmoid(beta (H_hat - eps)); coarse voxels with a > kappa are kept.
A hard threshold alone would make Eq. 5 redundant, so the kept voxels' decoder features are scaled
by a before they are lifted: the downstream losses then reach the RoI head through a (the paper's
"soft" suppression). Lifting (`sparse.lift_features`) takes the fine voxels whose coarse parent is
kept and concatenates the parent's scaled features onto their stem features: the set I.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..sparse.modules import SparseConv3d, SparseInverseConv3d
from ..sparse.ops import coarsen, lift_features
from ..sparse.tensor import SparseTensor
from .blocks import ConvNormAct, residual_stack, run_stack
from .config import ModelConfig


@dataclass
class RoIOutput:
    coarse: SparseTensor  # the coarse voxel set with the decoder's features (before scaling)
    fine_to_coarse: torch.Tensor  # (N,) int64 parent of every fine voxel
    logits: torch.Tensor  # (Nc,) RoI logit h
    attention: torch.Tensor  # (Nc,) a of Eq. 5
    keep: torch.Tensor  # (Nc,) bool, a > kappa


class RoIHead(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        widths = list(config.roi_channels)
        norm = config.norm
        self.levels = len(widths)
        self.encoders = nn.ModuleList()
        self.downs = nn.ModuleList()
        for level, width in enumerate(widths):
            if level == 0:
                self.encoders.append(residual_stack(config.stem_channels, width, max(config.roi_blocks, 1),
                                                    "roi0", norm))
            else:
                self.downs.append(ConvNormAct(SparseConv3d(widths[level - 1], width, 3, stride=2, padding=1, bias=False,
                                                           indice_key=f"roi_down{level}"), width, norm))
                self.encoders.append(residual_stack(width, width, config.roi_blocks, f"roi{level}", norm))
        self.ups = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.decoders = nn.ModuleList()
        for level in range(self.levels - 1, 0, -1):
            lower = widths[level - 1]
            self.ups.append(ConvNormAct(SparseInverseConv3d(widths[level], lower, 3, indice_key=f"roi_down{level}",
                                                            bias=False), lower, norm))
            self.fuse.append(nn.Linear(2 * lower, lower))
            self.decoders.append(residual_stack(lower, lower, config.roi_blocks, f"roi{level - 1}", norm))
        self.head = nn.Linear(widths[0], 1)
        # start from "everything is foreground" so that early training keeps every coarse voxel
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, 2.0)

    @property
    def out_channels(self) -> int:
        return self.config.roi_channels[0]

    def forward(self, fine: SparseTensor) -> RoIOutput:
        coarse, fine_to_coarse = coarsen(fine, self.config.coarse_factor, "mean")
        x = run_stack(self.encoders[0], coarse)
        skips = [x]
        for level in range(1, self.levels):
            x = run_stack(self.encoders[level], self.downs[level - 1](x))
            skips.append(x)
        for i, level in enumerate(range(self.levels - 1, 0, -1)):
            up = self.ups[i](x)
            skip = skips[level - 1]
            fused = self.fuse[i](torch.cat([up.features, skip.features.to(up.features.dtype)], dim=1))
            x = run_stack(self.decoders[i], up.replace_feature(torch.relu(fused)))
        logits = self.head(x.features).squeeze(1)
        c = self.config
        attention = torch.sigmoid(c.roi_beta * (torch.sigmoid(logits.float()) - c.roi_eps))
        return RoIOutput(x, fine_to_coarse, logits, attention, attention > c.roi_kappa)


def lift(fine: SparseTensor, roi: RoIOutput) -> tuple[SparseTensor, torch.Tensor]:
    """The set I: kept fine voxels with [stem features, a x parent decoder features].
    Returns (I, selected (M,) indices into the fine voxels)."""
    scaled = roi.coarse.replace_feature(roi.coarse.features * roi.attention.to(roi.coarse.features.dtype)[:, None])
    lifted, selected, _parent = lift_features(fine, scaled, roi.keep)
    return lifted, selected
