"""How many ground-truth object voxels reach the pose head, and what K costs: measured on dense bins.

For generated bins of several sizes (parts per bin) at several voxel sizes (TSDF input, the
synthetic-2mm rig: 4 cameras of 640x512), with exact heads:
  RoI         a coarse voxel is kept when its target H of Eq. 3 passes Eq. 5 (a > kappa), as a
              head that predicted H exactly would;
  objectness  p_obj = 1 on the ground-truth object voxels, 0 elsewhere,
it reports the object voxels of the scene, those in I (after the RoI stage), K of the adaptive
top-K and those in I' (after top-K), for the ModelConfig's topk_tau / topk_min / topk_max. The
target (issue 19): >= 98 % of the object voxels reach I' in a 40-part bin at 2 mm.

With --pose-memory it also runs the pose head (default widths) forward and backward on the K
voxels of each bin and reports its peak memory: torch.cuda.max_memory_allocated on CUDA; on the
CPU the growth of the process's peak resident set, measured in a fresh subprocess per bin.

  python benchmarks/measure_topk.py --voxels 0.002,0.00125 --parts 10,25,40 --bins 2
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys

import numpy as np
import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import ModelConfig, TargetConfig
from sdt6d_warp.model.heads import adaptive_topk
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.targets import BatchGT, assign_voxels, roi_heatmap
from sdt6d_warp.sparse import coarsen
from _common import device_name  # noqa: E402


def bin_counts(sample, objects, mc: ModelConfig, device: str) -> dict:
    """Object voxels in the scene, in I and in I' for one bin, with exact RoI and objectness heads."""
    x = batch_scenes([SceneFuser("tsdf", mc.voxel_size, device).fuse_sample(sample)], mc)
    gt = BatchGT.from_scenes([sample.poses_m2w], [objects.class_of(sample.obj_ids)], device)
    tc = TargetConfig()
    fg = assign_voxels(x, gt, objects, tc.object_distance_for(mc.voxel_size)) >= 0
    coarse, parent = coarsen(x, mc.coarse_factor)
    sc, sb = tc.sigma_metres(mc.voxel_size, mc.coarse_voxel_size)
    h = roi_heatmap(coarse, gt, objects, sc, sb)
    kept = (torch.sigmoid(mc.roi_beta * (h - mc.roi_eps)) > mc.roi_kappa)[parent]
    lifted = torch.nonzero(kept).squeeze(1)
    p_obj = fg[lifted].float()
    selected = adaptive_topk(p_obj, torch.zeros_like(lifted), 1, mc.topk_tau, mc.topk_min, mc.topk_max)
    return {"voxels": len(x), "object": int(fg.sum()), "in_I": int(fg[lifted].sum()), "I": len(lifted),
            "K": len(selected), "in_I_prime": int(fg[lifted[selected]].sum())}


def pose_head_peak(k: int, mc: ModelConfig, device: str, seed: int = 0) -> float:
    """Peak bytes of the pose head's forward + backward on k voxels of a bin-like surface set."""
    from sdt6d_warp.model.pose import PoseHead
    from sdt6d_warp.sparse.tensor import SparseTensor

    g = torch.Generator().manual_seed(seed)
    # k voxels on a few planes, as a surface is: coordinates unique, spread as a bin's parts are
    side = int(math.ceil(math.sqrt(k / 4)))
    a, b = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    planes = [torch.stack([a.flatten(), b.flatten(), torch.full_like(a.flatten(), 3 * i)], 1) for i in range(4)]
    coords = torch.cat(planes)[torch.randperm(4 * side * side, generator=g)[:k]].int()
    indices = torch.cat([torch.zeros(k, 1, dtype=torch.int32), coords], 1).to(device)
    head = PoseHead(mc, 2 * mc.obj_channels).to(device)
    feats = torch.randn(k, 2 * mc.obj_channels, generator=g).to(device).requires_grad_(True)
    x = SparseTensor(feats, indices, [int(c) + 1 for c in coords.max(0).values], 1, voxel_size=mc.voxel_size)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out = head(x)
    (out.offsets.square().sum() + out.rot6d.square().sum()).backward()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        return float(torch.cuda.max_memory_allocated() - base)
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", default="0.002,0.00125", help="voxel sizes in metres")
    ap.add_argument("--parts", default="10,25,40", help="parts per bin")
    ap.add_argument("--bins", type=int, default=2, help="bins per setting")
    ap.add_argument("--seed", type=int, default=7000, help="generator seed (no config trains on it)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--pose-memory", action="store_true", help="also the pose head's peak memory at each K")
    ap.add_argument("--set", nargs="*", default=[], help="ModelConfig overrides, e.g. topk_max=65536")
    ap.add_argument("--_pose-child", nargs=2, metavar=("K", "VOXEL"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    overrides = {k: type(getattr(ModelConfig(), k))(v) for k, v in (s.split("=", 1) for s in args.set)}
    if args._pose_child:
        mc = ModelConfig(voxel_size=float(args._pose_child[1]), **overrides)
        print(json.dumps({"peak": pose_head_peak(int(args._pose_child[0]), mc, args.device)}))
        return
    torch.set_num_threads(1)
    lib = PartLibrary()
    objects = ObjectSet.from_part_library(lib).to(args.device)
    print(f"device: {device_name(args.device)}; TSDF, 4 cameras 640x512, exact RoI and objectness heads; "
          f"ModelConfig overrides {overrides or 'none'}")
    head = (f"{'voxel mm':>8} {'parts':>5} {'bin':>3} {'N':>8} {'object':>7} {'in I':>7} {'|I|':>8} {'K':>7} "
            f"{'in I prime':>10} {'reach':>6}" + (f" {'pose GB':>8}" if args.pose_memory else ""))
    print(head)
    for voxel in (float(v) for v in args.voxels.split(",")):
        mc = ModelConfig(voxel_size=voxel, representation="tsdf", **overrides)
        for parts in (int(p) for p in args.parts.split(",")):
            gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=4, image_sizes=((640, 512),)),
                                 num_objects=(parts, parts), device=args.device)
            for b in range(args.bins):
                sample = gen.generate(args.seed + parts, scene_index=b).sample
                c = bin_counts(sample, objects, mc, args.device)
                line = (f"{voxel * 1e3:8.2f} {len(sample.obj_ids):5d} {b:3d} {c['voxels']:8d} {c['object']:7d} "
                        f"{c['in_I']:7d} {c['I']:8d} {c['K']:7d} {c['in_I_prime']:10d} "
                        f"{c['in_I_prime'] / max(c['object'], 1):6.3f}")
                if args.pose_memory:
                    if args.device.startswith("cuda"):
                        peak = pose_head_peak(c["K"], mc, args.device)
                    else:  # a fresh process: the peak resident set is per process
                        cmd = [sys.executable, __file__, "--device", "cpu", "--_pose-child", str(c["K"]), str(voxel),
                               "--set", *args.set]
                        peak = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True)
                                          .stdout.strip().splitlines()[-1])["peak"]
                    line += f" {peak / 1e9:8.2f}"
                print(line, flush=True)


if __name__ == "__main__":
    np.set_printoptions(suppress=True)
    main()
