"""Which unit for sigma_c = 6 and sigma_b = 4 of Eq. 3, and which eps: measured on generated scenes.

The paper gives sigma_c = 6, sigma_b = 4 without a unit. For each candidate unit (mm, fine voxels,
coarse voxels) this computes the RoI target H at every coarse voxel of generated bin scenes and
asks what an RoI head that predicted H exactly would keep under Eq. 5 with the default beta and
kappa (a > kappa <=> H > eps + logit(kappa) / beta): the RoI recall (fraction of the ground-truth
object voxels whose coarse parent is kept; the pose head never sees the others) and the fraction
of background voxels dropped (the saving). A trained head is judged by the same two figures in
validation (roi_recall). The unit and eps defaults in TargetConfig / ModelConfig come from here.

  python benchmarks/measure_roi_targets.py --scenes 10 --voxel 0.002
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import ModelConfig, TargetConfig
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.targets import BatchGT, assign_voxels, roi_heatmap
from sdt6d_warp.sparse import coarsen


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--voxel", type=float, default=0.002)
    ap.add_argument("--representation", default="tsdf", choices=["tsdf", "pc"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--eps", default="0.02,0.05,0.1,0.2,0.3")
    args = ap.parse_args()
    lib = PartLibrary()
    objects = ObjectSet.from_part_library(lib).to(args.device)
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=4, image_sizes=((640, 512),)), num_objects=(10, 25),
                         device=args.device)
    mc = ModelConfig(voxel_size=args.voxel, representation=args.representation)
    fuser = SceneFuser(mc.representation, mc.voxel_size, args.device)
    eps_list = [float(e) for e in args.eps.split(",")]
    logit_kappa = math.log(mc.roi_kappa / (1 - mc.roi_kappa)) / mc.roi_beta
    stats = {}
    for k in range(args.scenes):
        sample = gen.generate(args.seed, scene_index=k).sample
        x = batch_scenes([fuser.fuse_sample(sample)], mc)
        gt = BatchGT.from_scenes([sample.poses_m2w], [objects.class_of(sample.obj_ids)], args.device)
        inst = assign_voxels(x, gt, objects, TargetConfig().object_distance_for(mc.voxel_size))
        fg = inst >= 0
        coarse, parent = coarsen(x, mc.coarse_factor)
        for unit in ("mm", "fine", "coarse"):
            sc, sb = TargetConfig(roi_sigma_unit=unit).sigma_metres(mc.voxel_size, mc.coarse_voxel_size)
            H = roi_heatmap(coarse, gt, objects, sc, sb)
            for eps in eps_list:
                kept = (H > eps + logit_kappa)[parent]
                s = stats.setdefault((unit, eps), [0, 0, 0, 0])
                s[0] += int((kept & fg).sum())
                s[1] += int(fg.sum())
                s[2] += int((~kept & ~fg).sum())
                s[3] += int((~fg).sum())
    print(f"{args.scenes} generated scenes, {args.representation} at {args.voxel * 1e3:g} mm, coarse "
          f"{mc.coarse_voxel_size * 1e3:g} mm, beta {mc.roi_beta:g}, kappa {mc.roi_kappa:g}; an RoI head predicting H exactly")
    print(f"{'unit':>7} {'sigma_c mm':>10} {'sigma_b mm':>10} {'eps':>6} {'RoI recall':>11} {'background dropped':>19}")
    for (unit, eps), (kf, nf, db, nb) in sorted(stats.items()):
        sc, sb = TargetConfig(roi_sigma_unit=unit).sigma_metres(mc.voxel_size, mc.coarse_voxel_size)
        print(f"{unit:>7} {sc * 1e3:10.1f} {sb * 1e3:10.1f} {eps:6.2f} {kf / max(nf, 1):11.4f} {db / max(nb, 1):19.4f}")


if __name__ == "__main__":
    main()
