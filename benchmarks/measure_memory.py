"""Peak memory of one SubM layer and of the network's forward + backward on a generated bin.

  layer  one SubMConv3d 64 -> 64 (forward + backward, map cached) with the gather_mm algorithm,
         its pair workspace unbounded (one piece) and bounded (ConvConfig.gather_mm_workspace_bytes);
  model  SDT6D at the default widths, forward + backward of the training losses, batch 1, with
         the device's default conv algorithm; the RoI head of an untrained network keeps every
         coarse voxel and top-K is fed the ground-truth object voxels, as in early training.
Input: a generated bin (4 cameras 640x512, --parts parts) fused as a TSDF at each voxel size.

Peak memory: on CUDA torch.cuda.max_memory_allocated over the measured call (allocations, not
the caching allocator's reserve); on the CPU the growth of the process's peak resident set over
the call, each case in a fresh process (the peak is per process). The CPU figure includes what
the CPU allocator keeps and the Warp kernels' own buffers.

  python benchmarks/measure_memory.py --device cpu --voxels 0.002 --what layer,model
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys

import torch

from _common import device_name  # noqa: E402


def scene_input(voxel: float, parts: int, device: str, config):
    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.synth import CameraRig, SceneGenerator
    from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
    from sdt6d_warp.model.objects import ObjectSet
    from sdt6d_warp.model.targets import BatchGT

    lib = PartLibrary()
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=4, image_sizes=((640, 512),)),
                         num_objects=(parts, parts), device=device)
    sample = gen.generate(7100 + parts, scene_index=0).sample
    objects = ObjectSet.from_part_library(lib).to(device)
    x = batch_scenes([SceneFuser("tsdf", voxel, device).fuse_sample(sample)], config)
    gt = BatchGT.from_scenes([sample.poses_m2w], [objects.class_of(sample.obj_ids)], device)
    return x, gt, objects


class Peak:
    """Peak bytes above the level at entry (see the module docstring)."""

    def __init__(self, device: str):
        self.cuda = device.startswith("cuda")

    def __enter__(self):
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
        else:
            self.base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return self

    def __exit__(self, *exc):
        if self.cuda:
            torch.cuda.synchronize()
            self.bytes = torch.cuda.max_memory_allocated() - self.base
        else:
            self.bytes = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - self.base


def measure(what: str, voxel: float, parts: int, device: str, workspace: int | None) -> dict:
    from sdt6d_warp.model.config import ModelConfig, TargetConfig
    from sdt6d_warp.sparse import SubMConv3d
    from sdt6d_warp.sparse.conv_config import configured

    config = ModelConfig(representation="tsdf", voxel_size=voxel)
    x, gt, objects = scene_input(voxel, parts, device, config)
    changes = {} if workspace is None else {"gather_mm_workspace_bytes": workspace}
    with configured(**changes):
        if what == "layer":
            from sdt6d_warp.sparse.kernel_map import build_subm_map
            from sdt6d_warp.sparse.tensor import SparseTensor

            g = torch.Generator().manual_seed(0)
            conv = SubMConv3d(64, 64, 3, bias=False, indice_key="m", algo="gather_mm").to(device)
            # kernels compiled on a small set, the map of the real one built and cached before the
            # measurement (the CPU peak is a high-water mark: nothing as large may run before it)
            small = SparseTensor(torch.randn(2000, 64, generator=g).to(device), x.indices[:2000], x.spatial_shape,
                                 x.batch_size).replace_feature(torch.randn(2000, 64, generator=g).to(device))
            conv(small).features.sum().backward()
            kmap = build_subm_map(x.indices, x.spatial_shape, x.batch_size, 3)
            pairs = kmap.pairs(positions=True).offsets[-1]
            x.indice_dict["m"] = kmap
            feats = torch.randn(len(x), 64, generator=g).to(device).requires_grad_(True)
            with Peak(device) as peak:
                conv(x.replace_feature(feats)).features.square().sum().backward()
            return {"peak": peak.bytes, "voxels": len(x), "pairs": pairs}
        from sdt6d_warp.model.criterion import SDT6DCriterion
        from sdt6d_warp.model.losses import total_loss
        from sdt6d_warp.model.sdt6d import SDT6D

        model = SDT6D(config).to(device)
        crit = SDT6DCriterion(config, TargetConfig(), objects)
        instance = crit.assign(x, gt)
        with Peak(device) as peak:
            out = model(x, force_keep=instance >= 0)
            terms, _ = crit(x, out, gt, instance, torch.Generator().manual_seed(0))
            total_loss(terms, TargetConfig().loss_weights).backward()
        return {"peak": peak.bytes, "voxels": len(x), "lifted": len(out.lifted_index), "K": len(out.selected)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--voxels", default="0.002,0.00125")
    ap.add_argument("--what", default="layer,model")
    ap.add_argument("--parts", type=int, default=25)
    ap.add_argument("--_child", nargs=3, metavar=("WHAT", "VOXEL", "WORKSPACE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args._child:
        what, voxel, ws = args._child
        print(json.dumps(measure(what, float(voxel), args.parts, args.device, None if ws == "default" else int(ws))))
        return
    print(f"device: {device_name(args.device)}; TSDF bin of {args.parts} parts, 4 cameras 640x512")
    print(f"{'what':>6} {'voxel mm':>8} {'workspace':>12} {'voxels':>9} {'peak GB':>8}")
    for what in args.what.split(","):
        workspaces = ["default", str(1 << 62)] if what == "layer" else ["default"]
        for voxel in args.voxels.split(","):
            for ws in workspaces:
                cmd = [sys.executable, __file__, "--device", args.device, "--parts", str(args.parts),
                       "--_child", what, voxel, ws]
                done = subprocess.run(cmd, capture_output=True, text=True)
                label = "unbounded" if ws != "default" else "default"
                if done.returncode != 0:
                    why = ("killed (out of memory)" if done.returncode == -9 else
                           f"failed: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}")
                    print(f"{what:>6} {float(voxel) * 1e3:8.2f} {label:>12} {why}", flush=True)
                    continue
                r = json.loads(done.stdout.strip().splitlines()[-1])
                extra = f"  (|I| {r['lifted']}, K {r['K']})" if what == "model" else f"  ({r['pairs']} pairs)"
                print(f"{what:>6} {float(voxel) * 1e3:8.2f} {label:>12} {r['voxels']:9d} {r['peak'] / 1e9:8.2f}{extra}",
                      flush=True)


if __name__ == "__main__":
    main()
