"""SDT-6D network speed and memory on a generated bin scene: voxel counts after each stage (N input,
coarse, |I|, K), forward and forward+backward time (targets and losses included in the latter),
and peak memory, in fp32 and (CUDA) bf16 autocast, with the config's default widths.

The anchor is the paper's forward time (0.78 s at 2 mm on an RTX 5090, TSDF input; 0.72 s for the
point cloud), printed for reference only: no other implementation of SDT-6D exists to run here.

  python benchmarks/bench_model.py --device cuda:0 --representation tsdf --voxel 0.002
  python benchmarks/bench_model.py --device cpu --representation pc --voxel 0.004 --cameras 3 --width 640 --height 512
"""
from __future__ import annotations

import argparse

import torch

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import ModelConfig, TargetConfig
from sdt6d_warp.model.criterion import SDT6DCriterion
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.losses import total_loss
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D
from sdt6d_warp.model.targets import BatchGT
from _common import device_name, median_seconds  # noqa: E402

PAPER_FORWARD_S = {"tsdf": 0.78, "pc": 0.72}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--representation", default="tsdf", choices=["tsdf", "pc"])
    ap.add_argument("--voxel", type=float, default=0.002)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--objects", type=int, default=30)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    lib = PartLibrary()
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=args.cameras, image_sizes=((args.width, args.height),)),
                         num_objects=args.objects, device=str(device) if device.type == "cuda" else "cpu")
    sample = gen.generate(seed=0).sample
    objects = ObjectSet.from_part_library(lib).to(device)
    cfg = ModelConfig(representation=args.representation, voxel_size=args.voxel, num_classes=len(lib))
    fuser = SceneFuser(cfg.representation, cfg.voxel_size, device)
    fused = fuser.fuse_sample(sample)
    x = batch_scenes([fused], cfg)
    gt = BatchGT.from_scenes([sample.poses_m2w], [objects.class_of(sample.obj_ids)], device)
    model = SDT6D(cfg).to(device)
    crit = SDT6DCriterion(cfg, TargetConfig(), objects)
    instance = crit.assign(x, gt)
    print(f"device: {device_name(str(device))}; torch {torch.__version__}")
    print(f"untrained network: its RoI head keeps every coarse voxel (a trained one keeps fewer)")
    print(f"scene: {args.cameras} cameras {args.width}x{args.height}, {args.objects} parts, {args.representation} "
          f"at {args.voxel * 1e3:g} mm; params {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M")

    rows = []
    for precision in args.precisions.split(","):
        if precision == "bf16" and device.type != "cuda":
            continue
        autocast = dict(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

        def forward():
            with torch.no_grad(), torch.autocast(**autocast):
                return model(x)

        def step():
            with torch.autocast(**autocast):
                out = model(x, force_keep=instance >= 0)
            terms, _ = crit(x, out, gt, instance)
            total_loss(terms, crit.config.loss_weights).backward()

        model.eval()
        for _ in range(args.warmup):
            out = forward()
        t_fwd = median_seconds(forward, str(device), args.reps)
        counts = (len(x), len(out.roi.coarse), len(out.lifted_index), len(out.selected))
        model.train()
        for _ in range(args.warmup):
            step()
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        t_step = median_seconds(step, str(device), args.reps)
        peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
        rows.append((precision, counts, t_fwd, t_step, peak))

    print(f"{'precision':>9} {'N':>8} {'coarse':>7} {'|I|':>8} {'K':>7} {'forward ms':>11} {'fwd+bwd ms':>11} {'peak GiB':>9}")
    for precision, (n, nc, m, k), t_fwd, t_step, peak in rows:
        print(f"{precision:>9} {n:8d} {nc:7d} {m:8d} {k:7d} {t_fwd * 1e3:11.1f} {t_step * 1e3:11.1f} {peak:9.2f}")
    print(f"anchor: the paper's forward, {PAPER_FORWARD_S[args.representation] * 1e3:.0f} ms at 2 mm on an RTX 5090 "
          f"(IPD scenes; reported, not run here)")


if __name__ == "__main__":
    main()
