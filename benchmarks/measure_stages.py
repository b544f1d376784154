"""The staged heatmap's efficiency with a trained checkpoint on held-out generated scenes.

The paper's claim (Sec. 3.1): the RoI stage discards confidently identified background at coarse
resolution and the objectness heatmap with adaptive top-K keeps only task-relevant segments, so
the pose head runs on a small part of the scene. For each scene of a seed never used in training
or validation this reports the voxel counts N (input) -> |I| (after the RoI stage) -> K (after
top-K), the fraction of the background voxels dropped at each stage, the fraction of the ground-
truth object voxels still present (recall), and the forward time of each stage (the profiler
ranges sdt6d.stem / roi / lift / objectness / topk / pose of SDT6D.forward), with the device.

  python benchmarks/measure_stages.py --checkpoint sdt6d_warp/pretrained/demo.pt --scenes 20 --seed 3000
"""
from __future__ import annotations

import argparse
import statistics

import torch
from torch.profiler import ProfilerActivity, profile

from sdt6d_warp.model.criterion import SDT6DCriterion
from _common import add_held_out_arguments, device_name, held_out_scenes  # noqa: E402

STAGES = ("stem", "roi", "lift", "objectness", "topk", "pose")


def stage_milliseconds(prof, device: str) -> dict:
    """Per stage: the range's device time on CUDA, its wall (CPU) time on the CPU, in ms."""
    out = {s: 0.0 for s in STAGES}
    for event in prof.key_averages():
        if event.key.startswith("sdt6d."):
            name = event.key.split(".", 1)[1]
            if name in out:
                us = event.device_time_total if device.startswith("cuda") else event.cpu_time_total
                out[name] += us / 1e3
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_held_out_arguments(ap)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, config, step, objects, scenes, batcher = held_out_scenes(args.checkpoint, args.seed, args.scenes,
                                                                    args.device)
    criterion = SDT6DCriterion(config.model, config.targets, objects)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if args.device.startswith("cuda") else [])
    rows = []
    with torch.no_grad():
        warm = batcher([scenes[0]], train=False)
        model(warm.x)  # kernels compiled and caches filled before anything is timed
        for i in range(args.scenes):
            batch = batcher([scenes[i]], train=False)
            fg = criterion.assign(batch.x, batch.gt) >= 0
            with profile(activities=activities) as prof:
                out = model(batch.x)
                if args.device.startswith("cuda"):
                    torch.cuda.synchronize()
            in_i = torch.zeros_like(fg)
            in_i[out.lifted_index] = True
            in_k = torch.zeros_like(fg)
            in_k[out.selected_index] = True
            bg = ~fg
            n_bg, n_fg = max(int(bg.sum()), 1), max(int(fg.sum()), 1)
            rows.append({"N": len(fg), "I": int(in_i.sum()), "K": int(in_k.sum()),
                         "bg_dropped_roi": 1 - int((in_i & bg).sum()) / n_bg,
                         "bg_dropped_topk": 1 - int((in_k & bg).sum()) / n_bg,
                         "recall_roi": int((in_i & fg).sum()) / n_fg, "recall_topk": int((in_k & fg).sum()) / n_fg,
                         **stage_milliseconds(prof, args.device)})
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    mean = {k: statistics.fmean(r[k] for r in rows) for k in rows[0]}
    m = config.model
    print(f"checkpoint {args.checkpoint} (step {step}): {m.representation} at {m.voxel_size * 1e3:g} mm; "
          f"{args.scenes} scenes of seed {args.seed}; device {device_name(args.device)}")
    print(f"voxels (median): N {med['N']:.0f} -> |I| {med['I']:.0f} ({med['I'] / med['N']:.1%}) -> K {med['K']:.0f} "
          f"({med['K'] / med['N']:.1%})")
    print(f"background dropped (mean): RoI stage {mean['bg_dropped_roi']:.3f}, after top-K {mean['bg_dropped_topk']:.3f}")
    print(f"object-voxel recall (mean): after RoI {mean['recall_roi']:.3f}, after top-K {mean['recall_topk']:.3f}")
    print("forward ms per stage (median): " + ", ".join(f"{s} {med[s]:.1f}" for s in STAGES)
          + f"; total {sum(med[s] for s in STAGES):.1f}")


if __name__ == "__main__":
    main()
