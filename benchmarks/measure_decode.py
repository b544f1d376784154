"""Decoding settings measured on held-out generated scenes with a trained checkpoint: BOP AP for
DBSCAN's eps (relative to the smallest object diameter) and min_samples, the vote threshold, the
fraction of most confident voxels a cluster averages, and ICP on or off. The network runs once per
scene; every setting decodes the same outputs. The DecodeConfig defaults come from this table.

  python benchmarks/measure_decode.py --checkpoint RUN/best.pt --scenes 20 --seed 3000
"""
from __future__ import annotations

import argparse
import dataclasses

import torch

from sdt6d_warp.metrics.bop_ap import evaluate_bop24
from sdt6d_warp.metrics.sample_eval import detections_to_estimates, eval_models_of_parts, image_gt_of_sample
from sdt6d_warp.model.decode import decode
from _common import add_held_out_arguments, held_out_scenes  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_held_out_arguments(ap)
    ap.add_argument("--defaults-only", action="store_true", help="score the checkpoint's decoding settings alone")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, config, step, objects, scenes, batcher = held_out_scenes(args.checkpoint, args.seed, args.scenes,
                                                                    args.device)
    library = scenes.library
    cached = []
    with torch.no_grad():
        for i in range(args.scenes):
            scene = scenes[i]
            batch = batcher([scene], train=False)
            cached.append((scene.sample, batch, model(batch.x)))
    models = eval_models_of_parts(library.parts)
    gt = dict(image_gt_of_sample(s) for s, _, _ in cached)
    base = config.decode
    grid = {"dbscan_eps_rel": [0.05, 0.1, 0.2], "dbscan_min_samples": [3, 5, 10], "vote_tau": [0.3, 0.5, 0.7],
            "top_fraction": [0.25, 0.5, 1.0], "icp_iterations": [0, base.icp_iterations],
            "icp_distance_rel": [0.05, 0.1, 0.2, 0.3], "icp_radius_rel": [0.5, 0.75, 1.0]}
    if args.defaults_only:
        grid = {"vote_tau": [base.vote_tau]}
    print(f"checkpoint {args.checkpoint} (step {step}), {args.scenes} scenes of seed {args.seed}; "
          f"one setting changed at a time from the defaults {dataclasses.asdict(base)}")
    print(f"{'setting':>20} {'value':>7} {'AP':>6} {'AP25':>6} {'AP25mm':>7} {'detections':>11}")
    for name, values in grid.items():
        for value in values:
            cfg = dataclasses.replace(base, **{name: value})
            dets = []
            for sample, batch, out in cached:
                d = decode(batch.x, out, objects, cfg, [f.icp_points for f in batch.fused]).of_scene(0)
                dets.append({"obj_ids": d.obj_ids.cpu().numpy(), "scores": d.scores.cpu().numpy(),
                             "poses": d.poses.cpu().numpy()})
            s = evaluate_bop24(detections_to_estimates([c[0] for c in cached], dets), gt, models)
            n = sum(len(d["obj_ids"]) for d in dets)
            print(f"{name:>20} {value:>7} {s['AP']:6.3f} {s['AP25']:6.3f} {s['AP25mm']:7.3f} {n:11d}", flush=True)


if __name__ == "__main__":
    main()
